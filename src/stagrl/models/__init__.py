"""Neural networks (nn.Modules only; losses live in ``stagrl.algorithms``).

Trainers receive factories: ``make_actor(ActorConfig, ScenarioConfig)`` and
``make_critic(CriticConfig, ScenarioConfig)`` (STA-GRL), ``make_mlp_actor``,
``make_mlp_critic`` and ``make_q_critic`` (the zero-padded MLP baselines, MAPPO / MADDPG).
"""

from stagrl.models.mlp import (
    MLPActor,
    MLPActorConfig,
    MLPCritic,
    MLPCriticConfig,
    QCritic,
    make_mlp_actor,
    make_mlp_critic,
    make_q_critic,
)
from stagrl.models.stgga import MASKED_LOGIT, ActorConfig, STGGAActor, make_actor
from stagrl.models.tac_critic import CriticConfig, TopologyAwareCritic, make_critic

__all__ = [
    "MASKED_LOGIT",
    "ActorConfig",
    "CriticConfig",
    "MLPActor",
    "MLPActorConfig",
    "MLPCritic",
    "MLPCriticConfig",
    "QCritic",
    "STGGAActor",
    "TopologyAwareCritic",
    "make_actor",
    "make_critic",
    "make_mlp_actor",
    "make_mlp_critic",
    "make_q_critic",
]

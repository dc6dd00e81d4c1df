"""Neural networks (nn.Modules only; losses live in ``stagrl.algorithms``).

Trainers receive factories: ``make_actor(ActorConfig, ScenarioConfig)`` and
``make_critic(CriticConfig, ScenarioConfig)``.
"""

from stagrl.models.stgga import MASKED_LOGIT, ActorConfig, STGGAActor, make_actor
from stagrl.models.tac_critic import CriticConfig, TopologyAwareCritic, make_critic

__all__ = [
    "MASKED_LOGIT",
    "ActorConfig",
    "CriticConfig",
    "STGGAActor",
    "TopologyAwareCritic",
    "make_actor",
    "make_critic",
]

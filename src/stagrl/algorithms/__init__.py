"""Training algorithms (losses are pure functions) and the algorithm registry.

An algorithm is PPO plus a pair of model factories: :data:`ALGORITHMS` maps each name
to them, in this one place. ``stagrl.experiments.train`` trains any entry, and
``stagrl.policies.learned`` rebuilds its actor from a checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from torch import nn

from stagrl.algorithms.buffers import Minibatch, Rollout, RolloutBuffer, pad_stack
from stagrl.algorithms.gae import gae
from stagrl.algorithms.ppo import (
    NonFiniteError,
    PPOConfig,
    ValueNormalizer,
    log_prob_entropy,
    policy_loss,
    ppo_update,
    prepare,
    value_loss,
)
from stagrl.models import ActorConfig, CriticConfig, make_actor, make_critic


@dataclass(frozen=True)
class AlgoSpec:
    """Model factories ``(config, scenario) -> nn.Module`` and their config classes."""

    make_actor: Callable[..., nn.Module]
    make_critic: Callable[..., nn.Module]
    actor_config: type[Any]
    critic_config: type[Any]
    description: str = ""


ALGORITHMS: dict[str, AlgoSpec] = {
    "stagrl": AlgoSpec(
        make_actor,
        make_critic,
        ActorConfig,
        CriticConfig,
        "STA-GRL: STGGA actor + topology-aware critic, PPO",
    ),
}


def get_algorithm(name: str) -> AlgoSpec:
    """The registered algorithm ``name`` (``ValueError`` if unknown)."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(sorted(ALGORITHMS))}")
    return ALGORITHMS[name]


__all__ = [
    "ALGORITHMS",
    "AlgoSpec",
    "Minibatch",
    "NonFiniteError",
    "PPOConfig",
    "Rollout",
    "RolloutBuffer",
    "ValueNormalizer",
    "gae",
    "get_algorithm",
    "log_prob_entropy",
    "pad_stack",
    "policy_loss",
    "ppo_update",
    "prepare",
    "value_loss",
]

"""Training algorithms (losses are pure functions) and the algorithm registry.

An algorithm is a trainer (PPO, or MADDPG for ``"maddpg"``) plus a pair of model
factories: :data:`ALGORITHMS` maps each name to them, in this one place.
``stagrl.experiments.train`` trains any PPO entry (``stagrl.experiments.train_maddpg`` the
MADDPG one), and ``stagrl.policies.learned`` rebuilds its actor from a checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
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
from stagrl.config import ScenarioConfig
from stagrl.models import (
    ActorConfig,
    CriticConfig,
    MLPActorConfig,
    MLPCriticConfig,
    make_actor,
    make_critic,
    make_mlp_actor,
    make_mlp_critic,
    make_q_critic,
)
from stagrl.models.stgga_scorer import ScorerConfig, make_scorer


@dataclass(frozen=True)
class AlgoSpec:
    """Model factories ``(config, scenario) -> nn.Module`` and their config classes.

    ``trainer``: ``"ppo"`` (``stagrl.experiments.train``) or ``"maddpg"``
    (``stagrl.experiments.train_maddpg``). ``calibrate(actor_config, critic_config,
    scenario, seeds)``, when set, fills widths the configs leave open from a calibration
    rollout before a fresh run (the result is recorded in the checkpoint)."""

    make_actor: Callable[..., nn.Module]
    make_critic: Callable[..., nn.Module]
    actor_config: type[Any]
    critic_config: type[Any]
    description: str = ""
    trainer: str = "ppo"
    calibrate: Callable[..., tuple[Any, Any]] | None = None


def calibrate_padding(
    actor_config: MLPActorConfig,
    critic_config: MLPCriticConfig,
    scenario: ScenarioConfig,
    seeds: list[int],
) -> tuple[MLPActorConfig, MLPCriticConfig]:
    """Set an unset ``k_pad`` (actor) and ``task_cap`` (critic) to the largest number of
    observed tasks per agent and of open tasks per env in a calibration rollout: one
    episode per seed, uniformly random legal actions (generator seeded with ``seeds[0]``).
    Section 4.2: MAPPO zero-pads "to the maximum possible task limit observed during
    training"; a fixed width has to be chosen before training starts, so it is measured
    here, on the first iteration's training seeds."""
    if actor_config.k_pad is not None and critic_config.task_cap is not None:
        return actor_config, critic_config
    from stagrl.env import SwarmEnv  # the env is needed only for this rollout

    env = SwarmEnv(scenario, num_envs=len(seeds))
    obs = env.reset(seeds=list(seeds))
    gen = torch.Generator().manual_seed(int(seeds[0]))
    k_max, a_max = 1, 1
    e, n = len(seeds), scenario.num_agents
    for _ in range(scenario.horizon):
        k_max = max(k_max, int(obs["task_mask"].sum(-1).max()))
        a_max = max(a_max, int(obs["global_task_mask"].sum(-1).max()))
        legal = obs["action_mask"].float().reshape(e * n, -1)
        actions = torch.multinomial(legal, 1, generator=gen).reshape(e, n)
        obs, _, done, _ = env.step(actions)
        if bool(done.all()):
            break
    if actor_config.k_pad is None:
        actor_config = actor_config.replace(k_pad=k_max)
    if critic_config.task_cap is None:
        critic_config = critic_config.replace(task_cap=a_max)
    return actor_config, critic_config


ALGORITHMS: dict[str, AlgoSpec] = {
    "stagrl": AlgoSpec(
        make_actor,
        make_critic,
        ActorConfig,
        CriticConfig,
        "STA-GRL: STGGA actor + topology-aware critic, PPO",
    ),
    "mappo": AlgoSpec(
        make_mlp_actor,
        make_mlp_critic,
        MLPActorConfig,
        MLPCriticConfig,
        "MAPPO: zero-padded MLP actor + centralised MLP critic, the same PPO (section 4.2)",
        calibrate=calibrate_padding,
    ),
    "maddpg": AlgoSpec(
        make_mlp_actor,
        make_q_critic,
        MLPActorConfig,
        MLPCriticConfig,
        "MADDPG: zero-padded MLP actor (Gumbel-softmax), centralised Q critics (section 4.2)",
        trainer="maddpg",
        calibrate=calibrate_padding,
    ),
    "stagrl-auction": AlgoSpec(
        make_scorer,
        make_critic,
        ScorerConfig,
        CriticConfig,
        "STA-GRL as an edge scorer over auction-cover's bids, decentralised by its auction; "
        "trained by imitation of a centralised matching (ours)",
        trainer="scorer",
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
    "calibrate_padding",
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

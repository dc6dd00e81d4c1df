"""The one allocator interface: ``act(obs) -> actions``, batched.

Every allocator, heuristic or learned, is a :class:`Policy`. ``mode`` says which env entry
point its actions are for:

- ``"local"``: actions in eq. 3's space (0 = idle, k = k-th observed task) for
  :meth:`SwarmEnv.step`; decentralised allocators use only the agent's own observation.
- ``"global"``: a centralised assignment for :meth:`SwarmEnv.step_global` (column of
  ``obs["global_tasks"]``, ``RELEASE`` or ``KEEP``).
"""

from __future__ import annotations

from typing import ClassVar

import torch

from stagrl.config import FEATURES, ScenarioConfig


class Policy:
    """Base class. Subclasses set ``name`` and ``mode`` and implement :meth:`act`."""

    name: ClassVar[str] = ""
    mode: ClassVar[str] = "local"
    description: ClassVar[str] = ""
    learned: ClassVar[bool] = False  # built from a checkpoint (accepts checkpoint=, deterministic=)
    offline: ClassVar[bool] = False  # plans whole episodes in advance (seconds per episode)
    # seconds per episode (an offline or rolling planner): a default comparison runs it on
    # its first --offline-episodes episodes only
    slow: ClassVar[bool] = False
    paper_label: ClassVar[str | None] = None  # its name in the paper's tables (None: not there)
    # its row label in our tables when it is not the paper's (None: the registry name only)
    table_label: ClassVar[str | None] = None
    # relative cost per episode-agent (1 = a greedy step): sweeps start the slow shards first
    cost: ClassVar[float] = 1.0
    # a probe or a superseded allocator: runs when named (``--policy NAME``) but is left out
    # of the default comparison (``default_policies``), the tables and ``make demo``. Not
    # inherited: each class that is one says so in its own body.
    experimental: ClassVar[bool] = False
    # the scenario features beyond the paper (stagrl.config.FEATURES) it handles; a scenario
    # with any other feature on is refused (check_supports). Not inherited either: each
    # class declares its own (empty: the paper's scenario only).
    supports: ClassVar[frozenset[str]] = frozenset()

    def __init_subclass__(cls, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        if "experimental" not in vars(cls):
            cls.experimental = False
        if "supports" not in vars(cls):
            cls.supports = frozenset()

    def __init__(self, config: ScenarioConfig) -> None:
        self.cfg = config

    @classmethod
    def available(cls) -> bool:
        """Whether the policy can be built with its defaults (a learned policy needs its
        default checkpoint); the CLI's default comparison lists only available ones."""
        return True

    def env_config(self, config: ScenarioConfig) -> ScenarioConfig:
        """The scenario to build the env with for this policy: ``config`` itself unless the
        policy reads an optional observation (``greedy-eta``: ``service_intent``), which
        it then turns on. Such options add observation keys and change nothing else."""
        return config

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        """Called after each ``env.reset()`` with the episodes' seeds; clears any
        per-episode state. A stochastic policy seeds its per-episode random streams from
        ``seeds`` so that an episode is the same whatever batch it runs in."""

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``LongTensor [E, N]`` of actions for the observation ``obs`` (an allocator may
        return ``(actions, waypoint)``: idle agents' points, :meth:`SwarmEnv.step` and
        :meth:`SwarmEnv.step_global`)."""
        raise NotImplementedError


class OwnSlotsPolicy(Policy):
    """A local rule that sees only each agent's own slots: relayed ones
    (``obs["relayed"]``, ScenarioConfig.relay_hops) are hidden from its ``task_mask``, so
    it acts as it would without relay (the actions index the same slots)."""

    mode = "local"

    def __init__(self, rule: Policy) -> None:
        if rule.mode != "local":
            raise ValueError(f"{rule.name!r} is not a local rule; only local rules read slots")
        super().__init__(rule.cfg)
        self.rule = rule
        self.name = f"{rule.name} (own slots)"

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        self.rule.reset(num_envs, seeds)

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        if "relayed" in obs:
            obs = {**obs, "task_mask": obs["task_mask"] & ~obs["relayed"]}
        return self.rule.act(obs)


def unsupported(policy: Policy | type[Policy], config: ScenarioConfig) -> list[str]:
    """The features on in ``config`` that ``policy`` (an instance or a class) does not
    handle, in :data:`~stagrl.config.FEATURES` order."""
    on = config.features()
    return [f for f in FEATURES if f in on and f not in policy.supports]


def check_supports(policy: Policy | type[Policy], config: ScenarioConfig) -> None:
    """One-line ``ValueError`` naming the first feature of ``config`` that ``policy`` does
    not handle (docs/scenario.md); what ``stagrl evaluate`` and ``run_episodes`` call before
    running, and what ``make_env`` users call to check an allocator."""
    missing = unsupported(policy, config)
    if missing:
        handles = ", ".join(sorted(policy.supports)) or "none"
        raise ValueError(
            f"{policy.name} does not support the scenario feature {missing[0]} "
            f"(it handles: {handles})"
        )


def apply(env, policy: Policy, obs: dict[str, torch.Tensor]):
    """Ask ``policy`` for actions and step ``env`` through the matching entry point."""
    actions = policy.act(obs)
    step = env.step_global if policy.mode == "global" else env.step
    # an allocator may also return waypoints for its idle agents: (actions, waypoint)
    return step(*actions) if isinstance(actions, tuple) else step(actions)

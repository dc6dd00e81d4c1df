"""Availability-aware joint matching (ours, not in the paper): ``match`` and ``match-cover``.

:class:`JointMatchPolicy` is a centralised (``mode = "global"``) allocator that keeps
eq. 3's commitment: it never re-targets a travelling agent. Every step it matches, in one
assignment problem (:func:`~stagrl.policies.hungarian.assign_batch`):

- rows: the *free* agents (no task) and the agents *in service*, each counted at the
  time and place it can start flying: a free agent now, where it is; an agent in service
  when its service ends (:class:`~stagrl.policies.eta.ServiceClock`), at its task's site;
- columns: the arrived open tasks that nobody serves and no agent is flying to;
- pair cost: ``least-cost-reach``'s, slack plus ``flight_weight`` times the flight time
  (:func:`~stagrl.env.rules.slot_cost`), with the ETA ``r_i + flight_time(d_ij)``
  (``r_i`` the steps until i is free, :func:`~stagrl.env.rules.flight_time` the
  trapezoidal rest-to-rest flight) in place of the flight time;
- feasible pairs: ``ETA_ij <= tau_rem_j`` (reachable before the deadline) and, with
  ``reach``, ``d_ij <= reach`` metres;
- the finish rule (``finish``, ``least-cost-reach``'s): a pair whose service would not end
  before the horizon (``ETA_ij + tau_req_j > time left``) costs ``FINISH_PENALTY`` more,
  so the matching takes such pairs only where no finishing one can replace them.

The solver maximises the number of feasible pairs, then minimises the total cost. A free
agent gets its matched task; an agent in service keeps its task and its match is
*reserved* (nobody else is sent there this step; the matching is re-solved every step);
travelling agents keep their tasks (``KEEP``); unmatched free agents are released to the
idle point of ``cover`` (:class:`~stagrl.policies.coverage.IdlePositioning`; ``home``:
the paper's fly-home).

It reads what a central dispatcher has: every agent's position and target, every arrived
task, the services' start times (tracked from the observations).
"""

from __future__ import annotations

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import KEEP, RELEASE
from stagrl.env.rules import flight_time
from stagrl.policies.base import Policy
from stagrl.policies.clairvoyant import service_steps
from stagrl.policies.coverage import SCHEMES, IdlePositioning
from stagrl.policies.eta import ServiceClock
from stagrl.policies.hungarian import assign_batch, pair_distances
from stagrl.utils import is_num

# added to a pair that cannot finish before the horizon: above any sum of real costs
FINISH_PENALTY = 1.0e5


def match_costs(
    obs: dict[str, torch.Tensor],
    config: ScenarioConfig,
    left: np.ndarray,
    flight_weight: float = 2.0,
    reach: float | None = None,
    finish: bool = True,
    travelling: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cost matrices of a batch for :func:`assign_batch` (module docstring: the rule).

    ``left [E, N]``: steps until each agent is free (0 when not in service). With
    ``travelling`` the travelling agents are rows too, counted at their task's site when
    its service would end (flight there, then ``tau_req``). Returns ``(cost [E, N, A],
    free [E, N], busy [E, N])``: cost in seconds (``inf`` for forbidden pairs), the free
    rows and the rows that only reserve (in service, or travelling)."""
    in_service = obs["in_service"].numpy()  # [E, N]
    free = (obs["target"] < 0).numpy() & ~in_service  # [E, N]
    target = obs["global_target"].numpy()  # [E, N] column, -1 none
    flying = (target >= 0) & ~in_service  # [E, N]
    busy = in_service | flying if travelling else in_service
    _agent, feats, agents, tasks, dist = pair_distances(obs, config, free | busy)
    e, _n, a = dist.shape
    # columns: open, unserved tasks no travelling agent flies to (no re-targeting)
    flown_to = np.zeros((e, a + 1), dtype=bool)  # column a: sink
    flown_to[np.arange(e)[:, None], np.where(flying, target, a)] = True
    tasks = tasks & ~flown_to[:, :a]  # [E, A]
    time_scale = np.float32(max(config.deadline_max, config.service_max))
    ready = left.astype(np.float64) * config.dt  # [E, N] s until free
    if travelling and a:
        # a travelling agent: from its task's site, once it has flown there and served it
        col = np.maximum(target, 0)[..., None]  # [E, N, 1]
        site = np.take_along_axis(feats[..., :2], col, axis=1)  # [E, N, 2] normalised
        scale = np.float32(config.world_size)
        there = np.take_along_axis(dist, col, axis=2)[..., 0]  # [E, N] m
        d_site = np.sqrt(((site[:, :, None] - feats[:, None, :, :2]) ** 2).sum(-1)) * scale
        dist = np.where(flying[..., None], d_site, dist)  # [E, N, A] m
        req = np.take_along_axis(feats[..., 2], col[..., 0], axis=1) * time_scale  # [E, N]
        trip = flight_time(torch.from_numpy(there), *_limits(obs, config, 0)).numpy()
        trip = trip + service_steps(req, config) * config.dt
        ready = np.where(flying, trip, ready)
    fly = flight_time(torch.from_numpy(dist), *_limits(obs, config, 1)).numpy()
    eta = ready[:, :, None] + fly  # [E, N, A] s
    remaining = feats[..., 3] * time_scale  # [E, A] tau_rem (s)
    slack = remaining[:, None] - eta  # [E, N, A]
    cost = slack + flight_weight * eta  # least-cost-reach's slot_cost with the ETA
    allowed = agents[:, :, None] & tasks[:, None] & (slack >= 0)
    if "global_task_type" in obs:  # capability types (ours): only pairs of the same type
        allowed &= (obs["agent_type"][:, :, None] == obs["global_task_type"][:, None]).numpy()
    if reach is not None:
        allowed &= dist <= reach
    if finish:
        time_left = obs["time_left"].numpy()[..., None] * time_scale  # [E, N, 1] s
        late = eta + feats[:, None, :, 2] * time_scale > time_left  # [E, N, A]
        cost = cost + np.where(late, FINISH_PENALTY, 0.0)
    return np.where(allowed, cost, np.inf), agents & free, agents & busy


def _limits(obs: dict[str, torch.Tensor], config: ScenarioConfig, axes: int) -> tuple:
    """``(v_max, a_max)`` for :func:`flight_time`: the scenario's, or with speed classes
    (``obs["agent_kin"]``, ours) each agent's own as float64 ``[E, N]`` tensors with
    ``axes`` trailing axes (1: against the task columns ``[E, N, A]``)."""
    if "agent_kin" not in obs:
        return config.v_max, config.a_max
    kin = obs["agent_kin"].double()  # [E, N, 2]
    v, a = kin[..., 0] * config.v_max, kin[..., 1] * config.a_max
    return v.reshape(*v.shape, *(1,) * axes), a.reshape(*a.shape, *(1,) * axes)


class JointMatchPolicy(Policy):
    """The joint matching of free and in-service agents to the open tasks (module
    docstring). Options: ``reach`` (m, default 0 = no limit; ``least-cost-reach``'s is
    600), ``flight_weight`` (default 2, ``least-cost-reach``'s), ``finish`` (default True)
    ``cover`` (idle positioning scheme, :data:`~stagrl.policies.coverage.SCHEMES`;
    default ``home``) and ``travelling`` (default False: True counts travelling agents
    too, at their task's site when its service would end; they only reserve). After each
    :meth:`act`, ``reserved [E, N]`` holds the column each agent in service (or, with
    ``travelling``, travelling) reserves (-1 none)."""

    name = "match"
    mode = "global"
    description = "joint least-cost matching of free and in-service agents (no re-targeting)"
    # a central dispatcher: no agent-to-agent radio in its model
    supports = frozenset({"speed_classes", "task_types"})
    cover_default = "home"

    def __init__(
        self,
        config: ScenarioConfig,
        reach: float = 0.0,
        flight_weight: float = 2.0,
        finish: bool = True,
        cover: str | None = None,
        travelling: bool = False,
    ) -> None:
        super().__init__(config)
        if not (is_num(reach) and reach >= 0):
            raise ValueError(f"{self.name}: reach must be metres >= 0 (0 = none), got {reach!r}")
        if not (is_num(flight_weight) and 0 <= flight_weight < 1e3):
            raise ValueError(
                f"{self.name}: flight_weight must be in [0, 1000), got {flight_weight!r}"
            )
        for key, flag in (("finish", finish), ("travelling", travelling)):
            if not isinstance(flag, bool):
                raise ValueError(f"{self.name}: {key} must be true or false, got {flag!r}")
        self.travelling = travelling
        cover = self.cover_default if cover is None else cover
        if cover not in SCHEMES:
            raise ValueError(
                f"{self.name}: cover must be one of {', '.join(SCHEMES)}, got {cover!r}"
            )
        self.reach = float(reach) if reach > 0 else None
        self.flight_weight = float(flight_weight)
        self.finish = finish
        self.cover = IdlePositioning(config, cover)
        self.clock = ServiceClock(config)
        self.reserved = np.zeros((0, config.num_agents), dtype=np.int64)

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        self.clock.reset()
        self.cover.reset()

    def act(self, obs: dict[str, torch.Tensor]):
        left = self.clock.update(obs)  # [E, N] steps
        cost, free, busy = match_costs(
            obs, self.cfg, left, self.flight_weight, self.reach, self.finish, self.travelling
        )
        pick = assign_batch(cost)  # [E, N] column or -1
        return self.assignment(obs, pick, free, busy)

    def assignment(self, obs: dict[str, torch.Tensor], pick: np.ndarray, free, busy):
        """The env's actions for the matched columns ``pick [E, N]`` (-1: none): a free
        agent's task or release, a busy agent's reservation kept; idle agents' cover points
        unless ``cover = "home"``."""
        out = np.where(free, np.where(pick >= 0, pick, RELEASE), KEEP)  # [E, N]
        self.reserved = np.where(busy, pick, -1)
        assignment = torch.from_numpy(out.astype(np.int64))
        if self.cover.scheme == "home":
            return assignment
        return assignment, self.cover.points(obs, free & (pick < 0))  # [E, N], [E, N, 2]


class MatchCoverPolicy(JointMatchPolicy):
    """``match`` whose idle agents wait on the lattice (``cover = "lattice"``): the best
    centralised combination of the screen in docs/studies/01-ladder.md."""

    name = "match-cover"
    description = "match + idle agents on a lattice of stations"
    supports = JointMatchPolicy.supports
    cover_default = "lattice"

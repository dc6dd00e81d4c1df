"""HA (paper section 4.2) and a deadline-aware variant: centralised optimal matchings.

Both are ``mode = "global"`` allocators for :meth:`SwarmEnv.step_global`. They see every
agent and every open task (omniscient), build a Euclidean distance matrix between the
agents not in service and the open tasks nobody serves, and solve the rectangular
assignment problem with :func:`scipy.optimize.linear_sum_assignment`.

- :class:`HungarianPolicy` (``"hungarian"``, the paper's HA) recomputes only every
  ``interval`` steps (10 in the paper); in between every agent keeps what it has, so an
  agent whose task vanished idles until the next recomputation. That latency is the
  weakness of HA the paper points at.
- :class:`DeadlineHungarianPolicy` (``"hungarian-dl"``, not in the paper) recomputes every
  step and never pairs an agent with a task it cannot reach before the task's deadline.
- :class:`CommittedHungarianPolicy` (``"hungarian-dl-commit"``, ours) is ``hungarian-dl``
  bound by eq. 3's commitment, as every decentralised allocator is: it matches only the
  free agents, to the tasks no agent is flying to, and never re-targets a travelling one.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from stagrl.config import ScenarioConfig
from stagrl.env import KEEP, RELEASE
from stagrl.policies.base import Policy


def assign(cost: np.ndarray) -> np.ndarray:
    """Min-cost matching of the rows of ``cost [R, C]`` to its columns.

    ``inf`` entries are forbidden pairs. The result ``[R]`` (int64) holds each row's column,
    or -1 for a row left unmatched; columns are used at most once. Among all matchings of
    allowed pairs it has the most pairs and, among those, the least total cost.
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 2:
        raise ValueError(f"cost must be a 2-D array [R, C], got shape {list(cost.shape)}")
    return assign_batch(cost[None])[0]


def assign_batch(cost: np.ndarray, envs: np.ndarray | None = None) -> np.ndarray:
    """:func:`assign` for each matrix of ``cost [E, R, C]`` (only the envs listed in
    ``envs``, if given; the other rows of the result stay -1). Returns ``[E, R]`` int64."""
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 3:
        raise ValueError(f"cost must be a 3-D array [E, R, C], got shape {list(cost.shape)}")
    if np.isnan(cost).any() or np.isneginf(cost).any():
        raise ValueError("cost must hold finite numbers or +inf (forbidden), got NaN or -inf")
    out = np.full(cost.shape[:2], -1, dtype=np.int64)  # [E, R]
    allowed = np.isfinite(cost)  # [E, R, C]
    if not allowed.any():
        return out
    # A forbidden pair costs more than any difference between sums of real costs, so the
    # solver first maximises the number of allowed pairs, then minimises their cost: going
    # from f to f + 1 allowed pairs saves `big` and adds at most hi + f * (hi - lo).
    real = cost[allowed]
    lo, hi = float(real.min()), float(real.max())
    big = hi + min(cost.shape[1:]) * (hi - lo) + 1.0
    filled = np.where(allowed, cost, big)  # [E, R, C]
    # rows / columns with no allowed pair cannot change the optimum: leave them out
    row_ok, col_ok = allowed.any(2), allowed.any(1)  # [E, R], [E, C]
    for e in range(cost.shape[0]) if envs is None else envs:
        rows, cols = np.flatnonzero(row_ok[e]), np.flatnonzero(col_ok[e])
        if rows.size == 0:
            continue
        sub = filled[e, rows][:, cols]  # [r, c]
        r, c = linear_sum_assignment(sub)
        ok = sub[r, c] < big
        out[e, rows[r[ok]]] = cols[c[ok]]
    return out


def travel_time(dist: np.ndarray, v_max: float, a_max: float) -> np.ndarray:
    """Estimated time (s) to fly ``dist`` (m) from rest to rest: ``d / v_max + v_max / a_max``.

    Cruise at ``v_max`` plus an allowance for the speed ramps: accelerating from rest and
    braking to a stop take ``v_max / a_max`` each while covering half the distance a cruise
    would, so each costs ``v_max / (2 a_max)`` extra. Short hops that never reach
    ``v_max`` are overestimated, which errs on the safe side.
    """
    return dist / v_max + v_max / a_max


def pair_distances(
    obs: dict[str, torch.Tensor], config: ScenarioConfig, agents: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(agent [E, N, 6], global task features [E, A, 6], agents [E, N], tasks [E, A],
    dist [E, N, A])``: the agents that may be matched (``agents``, less the grounded ones
    when ``config.ground_when_empty``), the open tasks nobody serves, and agent-task
    distances in metres (float32, as the observation)."""
    agent = obs["agent"].numpy()  # [E, N, 6]
    feats = obs["global_tasks"].numpy()  # [E, A, 6]
    if config.ground_when_empty:
        agents = agents & (agent[..., 5] > 0)
    tasks = obs["global_task_mask"].numpy() & (feats[..., 5] == 0)  # [E, A]
    scale = np.float32(config.world_size)
    dx = (agent[:, :, None, 0] - feats[:, None, :, 0]) * scale  # [E, N, A]
    dy = (agent[:, :, None, 1] - feats[:, None, :, 1]) * scale  # [E, N, A]
    return agent, feats, agents, tasks, np.sqrt(dx * dx + dy * dy)


def global_costs(
    obs: dict[str, torch.Tensor], config: ScenarioConfig, deadline_aware: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Agent-task distance matrices of a batch, for :func:`assign_batch`.

    Returns ``(cost [E, N, A], agents [E, N])``: distances in metres, ``inf`` unless the
    agent may be (re)assigned and the task is open and nobody serves it; ``agents`` marks
    the agents that may be (re)assigned (not in service, and not grounded when
    ``config.ground_when_empty``). With ``deadline_aware`` a pair whose :func:`travel_time`
    exceeds the task's tau_rem is forbidden too.
    """
    agents = ~obs["in_service"].numpy()  # [E, N]
    agent, feats, agents, tasks, dist = pair_distances(obs, config, agents)
    allowed = agents[:, :, None] & tasks[:, None]  # [E, N, A]
    if deadline_aware:
        time_scale = max(config.deadline_max, config.service_max)
        remaining = feats[..., 3] * np.float32(time_scale)  # [E, A] tau_rem (s)
        allowed &= travel_time(dist, config.v_max, config.a_max) <= remaining[:, None]
    return np.where(allowed, dist, np.inf), agents


class HungarianPolicy(Policy):
    """HA (section 4.2): global min-distance matching recomputed every ``interval`` steps.

    On a recomputation step (``round(t / dt)`` a multiple of ``interval``) every agent not
    in service is matched to an open unserved task, travelling agents included (they may
    be re-targeted); agents left over are released (they fly home) and agents in service
    keep their task. On other steps every agent gets ``KEEP``.
    """

    name = "hungarian"
    paper_label = "HA"
    mode = "global"
    description = "HA: omniscient min-distance matching every 10 steps"
    deadline_aware: ClassVar[bool] = False

    def __init__(self, config: ScenarioConfig, interval: int = 10) -> None:
        super().__init__(config)
        if not isinstance(interval, int) or isinstance(interval, bool) or interval <= 0:
            raise ValueError(f"interval must be a positive integer, got {interval!r}")
        self.interval = interval

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        in_service = obs["in_service"].numpy()  # [E, N]
        out = np.full(in_service.shape, KEEP, dtype=np.int64)  # [E, N]
        steps = np.rint(obs["time"].numpy() / self.cfg.dt).astype(np.int64)  # [E]
        due = np.flatnonzero(steps % self.interval == 0)
        if due.size == 0:
            return torch.from_numpy(out)
        cost, agents = global_costs(obs, self.cfg, self.deadline_aware)
        pick = assign_batch(cost, due)  # [E, N]
        out[due] = np.where(agents[due], np.where(pick[due] >= 0, pick[due], RELEASE), KEEP)
        return torch.from_numpy(out)


class DeadlineHungarianPolicy(HungarianPolicy):
    """HA recomputed every step without pairs that would miss the deadline (not in paper).

    A pair is feasible when :func:`travel_time` ``d / v_max + v_max / a_max`` is at most
    the task's tau_rem. The matching maximises the number of feasible pairs, then
    minimises their total distance; agents with no feasible task are released.
    """

    name = "hungarian-dl"
    paper_label = None
    description = "HA every step, pairs that would miss the deadline excluded"
    deadline_aware = True

    def __init__(self, config: ScenarioConfig, interval: int = 1) -> None:
        super().__init__(config, interval=interval)


class CommittedHungarianPolicy(DeadlineHungarianPolicy):
    """``hungarian-dl`` under eq. 3's commitment (ours): a reference, not a contender.

    The centralised matchings may re-target travelling agents every step
    (:meth:`SwarmEnv.step_global`); a decentralised agent, learned or fixed, keeps its task
    until it completes it or the task disappears (eq. 3). This allocator sees what
    ``hungarian-dl`` sees but acts as eq. 3 lets an agent act: each step it matches the
    free agents (no target) to the open tasks no agent is flying to, deadline-feasible
    pairs only, and every travelling agent keeps its task. The difference between the two
    measures what re-targeting is worth (docs/results.md).
    """

    name = "hungarian-dl-commit"
    description = "hungarian-dl matching only free agents to untargeted tasks (eq. 3)"
    experimental = True  # a probe: what re-targeting is worth to hungarian-dl

    def __init__(self, config: ScenarioConfig) -> None:  # every step: no ``interval``
        super().__init__(config)

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        cost, agents = global_costs(obs, self.cfg, deadline_aware=True)  # [E, N, A], [E, N]
        e, _n, a = cost.shape
        target = obs["global_target"].numpy()  # [E, N] column targeted, -1 none
        free = agents & (target < 0)
        taken = np.zeros((e, a + 1), dtype=bool)  # column a: the agents with no target
        taken[np.arange(e)[:, None], np.where(target >= 0, target, a)] = True
        cost = np.where(free[:, :, None] & ~taken[:, None, :a], cost, np.inf)
        pick = assign_batch(cost)  # [E, N]
        out = np.where(free, np.where(pick >= 0, pick, RELEASE), KEEP)
        return torch.from_numpy(out.astype(np.int64))

"""Task generation (non-homogeneous Poisson arrivals) and the per-episode task table.

Every random draw of an episode happens here, at reset, from a NumPy generator seeded
with the episode's own seed. ``step`` is then deterministic given the actions, so an
episode depends on its seed only: not on the batch size or its slot in the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env.observation import _kernels, _use_kernels, work_buffer

# task status codes
ACTIVE = 0  # arrived (or future: see ``arrival``), nobody has started service
IN_SERVICE = 1
COMPLETED = 2
EXPIRED = 3

NEVER = float("inf")  # arrival time of padding slots


@dataclass
class Episode:
    """One episode's draws (NumPy, seconds and metres)."""

    seed: int
    home: np.ndarray  # [N, 2] agent start positions
    arrival: np.ndarray  # [M] arrival times, sorted, multiples of dt
    pos: np.ndarray  # [M, 2]
    deadline: np.ndarray  # [M] absolute time by which service must have started
    service: np.ndarray  # [M] tau_req
    # heterogeneous fleet (ours; None when the feature is off, docs/scenario.md)
    agent_type: np.ndarray | None = None  # [N] int64 capability type
    task_type: np.ndarray | None = None  # [M] int64 required type
    agent_v_max: np.ndarray | None = None  # [N] m/s of each agent's speed class
    agent_a_max: np.ndarray | None = None  # [N] m/s^2


# the features' own streams: PCG64 of [seed, tag], so a feature's draws leave the paper's
# draws (and each other's) as they are
TYPES_STREAM = 1
SPEED_STREAM = 2
RADIO_STREAM = 3


def arrival_times(cfg: ScenarioConfig, rng: np.random.Generator) -> np.ndarray:
    """Sorted continuous arrival times on [0, T*dt) of the NHPP with rate ``cfg.rate_at``.

    The count is Poisson(Lambda(T)) with Lambda(T) = lambda*T*dt for both profiles; given
    the count, arrival times are i.i.d. with density lambda(t)/Lambda(T), drawn by inverse
    CDF. For the ramp lambda*(0.5 + t/H), F(t) = (0.5 t + t^2/(2H))/H, so
    t = H*(sqrt(0.25 + 2u) - 0.5).
    """
    horizon_s = cfg.horizon * cfg.dt
    count = rng.poisson(cfg.arrival_rate * horizon_s)
    u = np.sort(rng.random(count))
    if cfg.rate_profile == "constant":
        return u * horizon_s
    return horizon_s * (np.sqrt(0.25 + 2.0 * u) - 0.5)


def sample_episode(cfg: ScenarioConfig, seed: int) -> Episode:
    """All random draws of the episode with this seed, in a fixed order."""
    rng = np.random.Generator(np.random.PCG64(seed))
    home = rng.random((cfg.num_agents, 2)) * cfg.world_size
    t_cont = arrival_times(cfg, rng)
    # tasks become visible at the first control step at or before their arrival instant
    arrival = np.minimum(np.floor(t_cont / cfg.dt), cfg.horizon - 1) * cfg.dt
    m = len(arrival)
    pos = rng.random((m, 2)) * cfg.world_size
    deadline = arrival + rng.uniform(cfg.deadline_min, cfg.deadline_max, m)
    service = rng.uniform(cfg.service_min, cfg.service_max, m)
    episode = Episode(seed, home, arrival, pos, deadline, service)
    if cfg.num_task_types:
        episode.agent_type, episode.task_type = draw_types(cfg, seed, m)
    if cfg.speed_classes:
        episode.agent_v_max, episode.agent_a_max = draw_speed_classes(cfg, seed)
    return episode


def class_counts(fractions: list[float], n: int) -> np.ndarray:
    """Agents per class: ``fraction * n`` rounded by largest remainder (ties to the earlier
    class), so the counts sum to ``n``."""
    share = np.asarray(fractions, dtype=np.float64) * n
    counts = np.floor(share).astype(np.int64)
    order = np.argsort(-(share - counts), kind="stable")
    counts[order[: n - int(counts.sum())]] += 1
    return counts


def draw_types(cfg: ScenarioConfig, seed: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Capability types (ours): agent types ``[N]`` a random permutation of ``i mod K``
    (every type as evenly manned as N allows), task types ``[M]`` uniform on ``0..K-1``;
    from the episode's types stream."""
    rng = np.random.Generator(np.random.PCG64([seed, TYPES_STREAM]))
    k = cfg.num_task_types
    agent_type = rng.permutation(np.arange(cfg.num_agents) % k).astype(np.int64)
    task_type = rng.integers(0, k, size=m).astype(np.int64)
    return agent_type, task_type


def draw_speed_classes(cfg: ScenarioConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Speed classes (ours): ``class_counts`` agents of each class, in a random order
    from the episode's speed stream; returns each agent's ``(v_max [N], a_max [N])``."""
    rng = np.random.Generator(np.random.PCG64([seed, SPEED_STREAM]))
    counts = class_counts([c[0] for c in cfg.speed_classes], cfg.num_agents)
    cls = rng.permutation(np.repeat(np.arange(len(counts)), counts))
    v = np.array([c[1] for c in cfg.speed_classes], dtype=np.float64)
    a = np.array([c[2] for c in cfg.speed_classes], dtype=np.float64)
    return v[cls], a[cls]


@dataclass
class TaskTable:
    """A batch of episodes' tasks as padded tensors. Slot j of env e is the j-th task to
    arrive in that episode (its id); padding slots have ``arrival = inf``. There is always
    at least one padding slot at the end (column ``M``), used as a scatter sink."""

    arrival: torch.Tensor  # [E, M] float32 (s)
    pos: torch.Tensor  # [E, M, 2] float32 (m)
    deadline: torch.Tensor  # [E, M] float32 (s)
    service: torch.Tensor  # [E, M] float32 (s)
    count: torch.Tensor  # [E] long, real tasks per env
    type: torch.Tensor | None = None  # [E, M] long required type (-1 padding), task_types

    @staticmethod
    def from_episodes(episodes: list[Episode]) -> TaskTable:
        e = len(episodes)
        m = max(len(ep.arrival) for ep in episodes) + 1
        arrival = np.full((e, m), NEVER, dtype=np.float32)
        pos = np.zeros((e, m, 2), dtype=np.float32)
        deadline = np.full((e, m), NEVER, dtype=np.float32)
        service = np.ones((e, m), dtype=np.float32)
        for i, ep in enumerate(episodes):
            k = len(ep.arrival)
            arrival[i, :k] = ep.arrival
            pos[i, :k] = ep.pos
            deadline[i, :k] = ep.deadline
            service[i, :k] = ep.service
        count = torch.tensor([len(ep.arrival) for ep in episodes], dtype=torch.long)
        types = None
        if episodes[0].task_type is not None:
            types = torch.full((e, m), -1, dtype=torch.long)
            for i, ep in enumerate(episodes):
                types[i, : len(ep.task_type)] = torch.from_numpy(ep.task_type)
        return TaskTable(
            torch.from_numpy(arrival),
            torch.from_numpy(pos),
            torch.from_numpy(deadline),
            torch.from_numpy(service),
            count,
            types,
        )


# ---------------------------------------------------------------------- lifecycle stages
# Pure functions of one step (docs/scenario.md, *Order of operations*): masks in, masks
# out. ``tgt [E, N]`` is each agent's target column of the task table (the padding sink
# column ``M`` when it has none); ``SwarmEnv._advance`` applies the results to its state.


def shared_targets(travelling: torch.Tensor, tgt: torch.Tensor, width: int) -> torch.Tensor:
    """ACR: travelling agents ``[E, N]`` whose target another travelling agent shares."""
    sink = width - 1
    tslot = torch.where(travelling, tgt, sink)  # [E, N]
    per_task = torch.zeros(tgt.shape[0], width).scatter_add_(1, tslot, travelling.float())
    return travelling & (per_task.gather(1, tslot) >= 2)


def service_starts(
    candidates: torch.Tensor, tgt: torch.Tensor, width: int, agent_idx: torch.Tensor
) -> torch.Tensor:
    """Service start: of the agents ``candidates [E, N]`` that reached an unstarted target
    in time this step, the lowest-index one per task starts it (the others lose it)."""
    n = tgt.shape[1]
    cslot = torch.where(candidates, tgt, width - 1)  # [E, N]
    first = torch.full((tgt.shape[0], width), n, dtype=torch.long).scatter_reduce_(
        1, cslot, torch.where(candidates, agent_idx, n), reduce="amin"
    )  # [E, M+1] lowest arriving agent per task
    return candidates & (first.gather(1, cslot) == agent_idx)


def service_done(
    in_service: torch.Tensor, starts: torch.Tensor, elapsed: torch.Tensor, tau_req: torch.Tensor
) -> torch.Tensor:
    """Completion (eq. 8): agents in service since an earlier step whose time on site
    ``elapsed`` reached their task's ``tau_req`` (1e-4 s tolerance for float steps)."""
    return in_service & ~starts & (elapsed >= tau_req - 1e-4)


def expiring(
    status: torch.Tensor, deadline: torch.Tensor, arrival: torch.Tensor, t: float, t_new: float
) -> torch.Tensor:
    """Expiry (eq. 6): arrived, unstarted tasks ``[E, M]`` whose deadline is before t + dt."""
    return (status == ACTIVE) & (deadline < t_new) & (arrival <= t)


@dataclass
class StepTasks:
    """What :func:`advance_tasks` decided this step, per agent ``[E, N]`` unless noted:
    ``travelling`` (a target, not in service), ``shared`` (ACR), ``starts`` and ``done``
    (service started / completed), the target task's ``t_start``, ``t_arrival``,
    ``t_deadline`` and ``t_service`` (s; the sink column's when none), ``expired [E, M]``
    and the per-env counts ``targeting``, ``num_shared``, ``completed``, ``num_expired``
    ``[E]``."""

    travelling: torch.Tensor
    shared: torch.Tensor
    starts: torch.Tensor
    done: torch.Tensor
    t_start: torch.Tensor
    t_arrival: torch.Tensor
    t_deadline: torch.Tensor
    t_service: torch.Tensor
    expired: torch.Tensor
    targeting: torch.Tensor
    num_shared: torch.Tensor
    completed: torch.Tensor
    num_expired: torch.Tensor


def advance_tasks(
    target: torch.Tensor,
    in_service: torch.Tensor,
    arrived: torch.Tensor,
    status: torch.Tensor,
    start_time: torch.Tensor,
    end_time: torch.Tensor,
    server: torch.Tensor,
    table: TaskTable,
    t: float,
    t_new: float,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, StepTasks]:
    """Stages 2 and 4-7 of a step (docs/scenario.md, *Order of operations*) for agents
    whose targets ``target [E, N]`` (task id, -1 none) drove this step's motion and who
    ``arrived [E, N]`` on them: conflicts, service starts (the lowest-index arriving agent
    wins), completions (eq. 8), expiry (eq. 6) and the targets that disappeared. Updates
    the task table's ``status``, ``start_time``, ``end_time`` and ``server [E, M]`` in
    place; returns the new ``in_service`` and ``target [E, N]`` and a :class:`StepTasks`.
    ``backend``: one numba kernel, or the torch reference (the stage functions above);
    both give the same bits."""
    if not _use_kernels(backend):
        return _advance_tasks_torch(
            target, in_service, arrived, status, start_time, end_time, server, table, t, t_new
        )
    e, n = target.shape
    m = status.shape[1]
    target, in_service = target.clone(), in_service.clone()
    b = {k: torch.empty(e, n, dtype=torch.bool) for k in ("trav", "shared", "starts", "done")}
    f = {k: torch.empty(e, n) for k in ("start", "arrival", "deadline", "service")}
    expired = torch.empty(e, m, dtype=torch.bool)
    counts = torch.empty(e, 4, dtype=torch.long)
    first = work_buffer("advance_first", (m,), np.int64)
    tally = work_buffer("advance_tally", (m,), np.int64)
    first.fill(n)
    tally.fill(0)
    _kernels.advance_tasks(
        *(x.numpy() for x in (target, in_service, arrived.contiguous(), status, start_time)),
        *(x.numpy() for x in (end_time, server, table.arrival, table.deadline, table.service)),
        np.float32(t), np.float32(t_new), first, tally,
        *(x.numpy() for x in b.values()), *(x.numpy() for x in f.values()),
        expired.numpy(), counts.numpy(),
    )  # fmt: skip
    out = StepTasks(
        b["trav"], b["shared"], b["starts"], b["done"], *f.values(), expired, *counts.unbind(1)
    )
    return in_service, target, out


def _advance_tasks_torch(
    target, in_service, arrived, status, start_time, end_time, server, table, t, t_new
):
    """The reference of :func:`advance_tasks`: batched torch ops, stage by stage."""
    e, n = target.shape
    sink = status.shape[1] - 1  # padding column that absorbs masked scatters
    agent_idx = torch.arange(n).expand(e, n)
    has = target >= 0
    tgt = torch.where(has, target, sink)  # [E, N] task slot (sink when none)
    # -- 2. decisions: conflicts on the targets that drive this step's motion (ACR)
    travelling = has & ~in_service  # [E, N]
    shared = shared_targets(travelling, tgt, sink + 1)  # [E, N]
    # -- 4. arrival / service start: the lowest-index arriving agent wins a task
    t_deadline = table.deadline.gather(1, tgt)  # [E, N] of each agent's target
    t_arrival = table.arrival.gather(1, tgt)
    t_service = table.service.gather(1, tgt)
    unstarted = status.gather(1, tgt) == ACTIVE
    cand = travelling & arrived & unstarted & (t_deadline >= t_new)
    starts = service_starts(cand, tgt, sink + 1, agent_idx)  # [E, N]
    sslot = torch.where(starts, tgt, sink)
    status.scatter_(1, sslot, IN_SERVICE)
    start_time.scatter_(1, sslot, t_new)
    server.scatter_(1, sslot, agent_idx)
    in_service = in_service | starts
    # -- 5. service progress / completion (eq. 8): on site for tau_req
    t_start = start_time.gather(1, tgt)
    done = service_done(in_service, starts, t_new - t_start, t_service)
    dslot = torch.where(done, tgt, sink)
    status.scatter_(1, dslot, COMPLETED)
    end_time.scatter_(1, dslot, t_new)
    in_service = in_service & ~done
    # -- 6. expiry (eq. 6): unstarted tasks past their deadline leave
    expired = expiring(status, table.deadline, table.arrival, t, t_new)  # [E, M]
    n_exp = expired.sum(1)  # [E]
    if bool(n_exp.any()):
        status.masked_fill_(expired, EXPIRED)
        end_time.masked_fill_(expired, t_new)
    # -- 7. targets that disappeared (served by another, expired, done) free agents
    keep = in_service | (has & (status.gather(1, tgt) == ACTIVE))
    out = StepTasks(
        travelling, shared, starts, done, t_start, t_arrival, t_deadline, t_service,
        expired, travelling.sum(1), shared.sum(1), done.sum(1), n_exp,
    )  # fmt: skip
    return in_service, torch.where(keep, target, -1), out

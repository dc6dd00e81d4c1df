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
    return Episode(seed, home, arrival, pos, deadline, service)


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
        return TaskTable(
            torch.from_numpy(arrival),
            torch.from_numpy(pos),
            torch.from_numpy(deadline),
            torch.from_numpy(service),
            count,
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

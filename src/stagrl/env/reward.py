"""Per-agent rewards of one step: the paper's eq. 7-10 and our ``tcr`` preset.

Every function is pure: tensors in, a per-agent reward term ``[E, N]`` out. ``SwarmEnv``
combines them with :func:`combine` in the order the paper writes eq. 7.

Presets (``ScenarioConfig.reward``; docs/scenario.md *Reward*):

- ``"paper"`` (eq. 7-10): ``w_comp * r_comp + w_dist * r_dist + w_exp * r_exp`` with the
  completion bonus ``1 + tau_rem(start) / tau_req`` paid to the agent that completes a task
  and the expiry penalty paid by every agent within R_obs of a task that expires.
- ``"tcr"`` (ours): ``w_comp`` paid to the agent that *starts* service, the same distance
  term, and each expiry charged ``w_exp / N`` to every agent of the team. Summed over the
  team and an episode its return is ``w_comp * started - w_exp * expired - w_dist * flown``,
  which ranks allocators as TCR does (the paper's bonus pays least for urgent tasks).
- ``"team"`` (ours): ``tcr`` with the start bonus shared too: each start pays ``w_comp / N``
  to every agent, so every agent's reward is the team's (fully cooperative); the team's
  return is that of ``tcr``, the credit is not (under ``tcr`` an agent keeps its own start
  bonus whole but bears 1/N of an expiry).
- ``"team-done"`` (ours): ``team`` paid at service *completion* instead of the start:
  each completion pays ``w_comp / N`` to every agent. The team's return is ``w_comp *
  completed - w_exp * expired - w_dist * flown``, TCR's own counts (a task started but
  still in service at the horizon pays nothing, as it counts in neither TCR nor
  completed/arrived).
- ``"coop"`` (ours): ``team`` with the distance term shared as well: each metre flown by
  any agent costs every agent ``w_dist / N``, so every agent's reward is the team's step
  reward / N (fully cooperative). The team's return is that of ``tcr`` and ``team``. Under
  ``team`` an agent's own flight costs it ``w_dist`` per metre while the start it flies to
  pays it ``w_comp / N``: for N = 30 a task more than ``w_comp / (N w_dist)`` = 167 m away
  is a loss to the agent that serves it, though a gain to the team.
- ``"coop-done"`` (ours): ``team-done`` with the distance term shared as in ``coop``.
"""

from __future__ import annotations

import numpy as np
import torch

from stagrl.env import observation as ob


def r_dist(flown: torch.Tensor) -> torch.Tensor:
    """eq. 9: minus the distance flown this step (m), ``[E, N]``."""
    return -flown


def r_comp(done: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
    """eq. 8: ``1 + tau_rem(t_start) / tau_req`` for each agent completing a task this step
    (``margin`` = tau_rem at service start / tau_req of the agent's target), else 0."""
    return torch.where(done, 1.0 + margin, 0.0)


def r_start(starts: torch.Tensor) -> torch.Tensor:
    """``tcr`` preset: 1 for each agent that starts service this step, else 0."""
    return starts.to(torch.float32)


def r_team(events: torch.Tensor) -> torch.Tensor:
    """``team``, ``team-done``, ``coop``, ``coop-done`` presets: each event of the env (an
    agent's service start, or its completion) shared as 1/N by every agent, ``[E, N]``
    from ``events [E, N]``."""
    n = events.shape[1]
    return (events.to(torch.float32).sum(1, keepdim=True) / n).expand(-1, n)


def r_dist_team(flown: torch.Tensor) -> torch.Tensor:
    """``coop`` / ``coop-done`` presets: eq. 9 shared, minus the team's distance flown
    this step (m) / N for every agent, ``[E, N]``."""
    n = flown.shape[1]
    return (-flown.sum(1, keepdim=True) / n).expand(-1, n)


def r_exp(agent_pos: torch.Tensor, expired_pos: torch.Tensor, valid: torch.Tensor, radius: float):
    """eq. 10: minus the number of tasks expiring this step within ``radius`` (R_obs) of
    each agent. ``agent_pos [E, N, 2]``, ``expired_pos [E, X, 2]``, ``valid [E, X]``."""
    d2 = ((agent_pos.unsqueeze(2) - expired_pos.unsqueeze(1)) ** 2).sum(-1)  # [E, N, X]
    seen = (d2 <= radius**2) & valid.unsqueeze(1)
    return -seen.sum(-1)  # [E, N]


def r_exp_tasks(
    agent_pos: torch.Tensor,
    task_pos: torch.Tensor,
    expired: torch.Tensor,
    radius: float,
    backend: str = "auto",
) -> torch.Tensor:
    """eq. 10 over the task table: :func:`r_exp` for the tasks with ``expired [E, M]``
    (positions ``task_pos [E, M, 2]``), by one numba pass or by compacting them first."""
    if ob._use_kernels(backend):
        out = torch.empty(agent_pos.shape[:2], dtype=torch.long)
        r2 = np.float32(radius**2)  # torch compares in float32
        ob._kernels.expiry_penalty(
            agent_pos.contiguous().numpy(), task_pos.contiguous().numpy(), expired.numpy(), r2,
            out.numpy(),
        )  # fmt: skip
        return out
    eidx, evalid = ob.compact(expired, backend)  # [E, X]
    epos = task_pos.gather(1, eidx.unsqueeze(-1).expand(-1, -1, 2))  # [E, X, 2]
    return r_exp(agent_pos, epos, evalid, radius)


def r_exp_team(n_expired: torch.Tensor, num_agents: int) -> torch.Tensor:
    """``tcr`` preset: each expiry of the env (``n_expired [E]``) charged 1/N to every
    agent, ``[E, N]`` (the team's sum is minus the env's expiries)."""
    return (-n_expired.to(torch.float32) / num_agents).unsqueeze(1).expand(-1, num_agents)


def combine(dist: torch.Tensor, comp: torch.Tensor, exp: torch.Tensor | None, cfg) -> torch.Tensor:
    """eq. 7: ``w_dist * r_dist + w_comp * r_comp + w_exp * r_exp``, in the order (and so
    the floating-point rounding) of the paper's form; ``exp`` is ``None`` when no task
    expired this step."""
    reward = cfg.w_dist * dist + cfg.w_comp * comp
    if exp is not None:
        reward = reward + cfg.w_exp * exp
    return reward

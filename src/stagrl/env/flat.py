"""The fixed-size views of a :class:`SwarmEnv` observation that external libraries read.

One layout, written once here, serves the PettingZoo adapter (:mod:`stagrl.env.pettingzoo`)
and the batched TorchRL env (:mod:`stagrl.env.torchrl`). K = ``max_obs_tasks`` observed-task
slots per agent, A = ``max_global_tasks`` global task slots. :func:`local_observation`,
:func:`action_mask` and :func:`global_state` are the readable definitions; :func:`views`
writes all three in one compiled pass (``_flat_kernels``), what the TorchRL env does each
step.

Local observation of agent i, ``[6 + 12K]`` float32 (all entries normalised as in
:mod:`stagrl.env.observation`)::

    [0:6]                 agent s_i^a = [x/L, y/L, vx/v_max, vy/v_max, psi/pi, e/e_max]
    [6 + 11j : 17 + 11j]  task slot j < K: eq. 11 [x/L, y/L, tau_req/S, tau_rem/S,
                          tau_rem/tau_req], eq. 12 [unit(p_i - p_k) (2), d/R_obs], then
                          neighbour intent [claimed, lead, nearer_free] (observation.claims)
    [6 + 11K + j]         1.0 if slot j holds an observed task, else 0.0 (features are 0)

with L the world side and S = max(deadline_max, service_max) (s). Slots are nearest first;
tasks beyond the K nearest are dropped (the env counts them). With
``ScenarioConfig.relay_hops`` (ours) relayed slots are ordinary slots here, told apart by
their distance: ``d/R_obs > 1`` (up to float32 rounding; ``obs["relayed"]`` is exact).

Action mask of agent i, ``[K + 1]`` bool: index 0 (idle) always; slot k+1 where slot k holds
a task *and* the agent is free (a committed agent's choice is ignored by the env, so only 0
is offered to it).

Global state, ``[6N + 7A]`` float32: every agent's s_i^a (``[N, 6]`` flattened), then the
first A open tasks of ``obs["global_tasks"]`` (eq. 11 + [in_service], ``[A, 6]``
flattened), then their presence bits ``[A]``. Open tasks beyond A are dropped and counted
(:func:`global_state` returns the count).
"""

from __future__ import annotations

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import _backend
from stagrl.env.observation import (
    AGENT_FEATURES,
    CLAIM_FEATURES,
    EDGE_FEATURES,
    GLOBAL_TASK_FEATURES,
    TASK_FEATURES,
)

SLOT_FEATURES = TASK_FEATURES + EDGE_FEATURES + CLAIM_FEATURES  # 11 per observed-task slot
BOUND_SLACK = 1e-3  # widening of every Box bound (float32 rounding of times and distances)


def obs_dim(max_obs_tasks: int) -> int:
    """Width of one agent's flat local observation: ``6 + 12K``."""
    return AGENT_FEATURES + max_obs_tasks * (SLOT_FEATURES + 1)


def state_dim(num_agents: int, max_global_tasks: int) -> int:
    """Width of the flat global state: ``6N + 7A``."""
    return num_agents * AGENT_FEATURES + max_global_tasks * (GLOBAL_TASK_FEATURES + 1)


def obs_bounds(cfg: ScenarioConfig, max_obs_tasks: int) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high) [6 + 12K]`` float32: the analytic range of every entry of the flat
    observation, widened by :data:`BOUND_SLACK`."""
    k = max_obs_tasks
    scale = max(cfg.deadline_max, cfg.service_max)  # SwarmEnv.time_scale
    agent_lo = [0.0, 0.0, -1.0, -1.0, -1.0, 0.0]
    agent_hi = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    # tau_rem of an observed (unstarted, unexpired) task is in [0, deadline_max]
    slot_lo = [0.0, 0.0, 0.0, 0.0, 0.0, -1.0, -1.0, 0.0, 0.0, -1.0, 0.0]
    # d/R_obs: at most 1, or, for a relayed task, R_obs + hops * comm_radius (and the
    # world's diagonal) over R_obs
    reach = cfg.obs_radius + cfg.relay_hops * cfg.comm_radius
    d_hi = min(reach, 2**0.5 * cfg.world_size) / cfg.obs_radius if cfg.relay_hops else 1.0
    slot_hi = [
        1.0,
        1.0,
        cfg.service_max / scale,
        cfg.deadline_max / scale,
        cfg.deadline_max / cfg.service_min,
        1.0,
        1.0,
        max(d_hi, 1.0),
        1.0,
        1.0,
        1.0,
    ]
    low = np.array(agent_lo + slot_lo * k + [0.0] * k, dtype=np.float64) - BOUND_SLACK
    high = np.array(agent_hi + slot_hi * k + [1.0] * k, dtype=np.float64) + BOUND_SLACK
    return low.astype(np.float32), high.astype(np.float32)


def local_observation(obs: dict[str, torch.Tensor], max_obs_tasks: int) -> torch.Tensor:
    """``[E, N, 6 + 12K]`` float32 flat local observations (layout in the module docstring)
    from a :class:`SwarmEnv` observation whose slot count K' is at most K."""
    seen = obs["task_mask"]  # [E, N, K']
    e, n, kk = seen.shape
    k = max_obs_tasks
    if kk > k:
        raise ValueError(
            f"observation has {kk} task slots, more than max_obs_tasks={k}: build the "
            f"SwarmEnv with config.max_obs_tasks = {k}"
        )
    out = torch.zeros(e, n, obs_dim(k))  # [E, N, D]; padding slots stay 0
    out[..., :AGENT_FEATURES] = obs["agent"]
    # the first K' slots are one contiguous run of each row: write them in one copy
    slots = torch.cat([obs["tasks"], obs["edges"], obs["claims"]], dim=-1)  # [E, N, K', 11]
    out[..., AGENT_FEATURES : AGENT_FEATURES + kk * SLOT_FEATURES] = slots.reshape(e, n, -1)
    start = AGENT_FEATURES + k * SLOT_FEATURES
    out[..., start : start + kk] = seen  # presence bits [E, N, K']
    return out


def action_mask(obs: dict[str, torch.Tensor], max_obs_tasks: int) -> torch.Tensor:
    """``[E, N, K + 1]`` bool: 0 always, slot actions where observed and the agent is free."""
    seen = obs["task_mask"]  # [E, N, K']
    e, n, kk = seen.shape
    mask = torch.zeros(e, n, max_obs_tasks + 1, dtype=torch.bool)
    mask[..., 0] = True
    mask[..., 1 : kk + 1] = seen & obs["free"].unsqueeze(-1)
    return mask


def global_state(
    obs: dict[str, torch.Tensor], max_global_tasks: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(state [E, 6N + 7A] float32, dropped [E] long)``: the flat global state (layout in
    the module docstring) and how many open tasks did not fit in the A slots."""
    agent = obs["agent"].float()  # [E, N, 6]
    gtasks, gmask = obs["global_tasks"], obs["global_task_mask"]  # [E, A', 6], [E, A']
    e, width = gmask.shape
    a = max_global_tasks
    keep = min(width, a)
    tasks = torch.zeros(e, a, GLOBAL_TASK_FEATURES)  # [E, A, 6]
    tasks[:, :keep] = gtasks[:, :keep]
    present = torch.zeros(e, a)  # [E, A]
    present[:, :keep] = gmask[:, :keep]
    dropped = gmask[:, keep:].sum(1)  # [E]
    state = torch.cat([agent.reshape(e, -1), tasks.reshape(e, -1), present], dim=-1)
    return state, dropped


def views(
    obs: dict[str, torch.Tensor], max_obs_tasks: int, max_global_tasks: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(local_observation, action_mask, global_state, dropped)`` of one observation, equal
    to the three functions above, written in one compiled pass (every entry once, no zeroed
    buffer or intermediate concatenation): what the batched TorchRL env returns each step.
    Without numba (or with ``STAGRL_NO_NUMBA``) it calls the three functions."""
    seen = obs["task_mask"]  # [E, N, K']
    e, n, kk = seen.shape
    k, a = max_obs_tasks, max_global_tasks
    if kk > k:
        raise ValueError(
            f"observation has {kk} task slots, more than max_obs_tasks={k}: build the "
            f"SwarmEnv with config.max_obs_tasks = {k}"
        )
    if _backend._kernels is None:  # the torch reference
        state, dropped = global_state(obs, a)
        return local_observation(obs, k), action_mask(obs, k), state, dropped
    from stagrl.env._flat_kernels import fill_views

    local = torch.empty(e, n, obs_dim(k))
    mask = torch.empty(e, n, k + 1, dtype=torch.bool)
    state = torch.empty(e, state_dim(n, a))
    dropped = torch.empty(e, dtype=torch.long)
    parts = ("agent", "tasks", "edges", "claims", "task_mask", "free")
    inputs = [obs[key].numpy() for key in parts]
    inputs += [obs["global_tasks"].numpy(), obs["global_task_mask"].numpy()]
    fill_views(*inputs, local.numpy(), mask.numpy(), state.numpy(), dropped.numpy())
    return local, mask, state, dropped

"""Feature widths and the per-node / per-edge feature maps of the observation (eq. 11, 12).

Normalisation: positions by the world side, velocities by v_max, heading by pi, energy by
capacity, times by ``time_scale`` (the larger of deadline_max and service_max), distances
in edge features by R_obs.
"""

from __future__ import annotations

import math

import torch

FAR = 1e9  # position of padding tasks: never within any sensing radius

AGENT_FEATURES = 6  # [x, y, vx, vy, psi, e]                      (s_i^a, section 2.1)
TASK_FEATURES = 5  # [x, y, tau_req, tau_rem, tau_rem/tau_req]     (eq. 11)
EDGE_FEATURES = 3  # [unit(p_i - p_k) (2), |p_i - p_k|]             (eq. 12)
GLOBAL_TASK_FEATURES = 6  # eq. 11 features + [in_service]
CLAIM_FEATURES = 3  # [claimed by a heard neighbour, its lead, a heard free agent is nearer] (ours)
SERVICE_INTENT_FEATURES = 2  # [a heard busy agent's next task and it is sooner, ETA lead] (ours)


def agent_features(
    pos: torch.Tensor,
    vel: torch.Tensor,
    heading: torch.Tensor,
    energy: torch.Tensor,
    world_size: float,
    v_max: float,
    energy_capacity: float,
) -> torch.Tensor:
    """``[E, N, 6]`` normalised agent state."""
    out = pos.new_empty(*heading.shape, AGENT_FEATURES)
    torch.div(pos, world_size, out=out[..., 0:2])
    torch.div(vel, v_max, out=out[..., 2:4])
    torch.div(heading, math.pi, out=out[..., 4])
    torch.div(energy, energy_capacity, out=out[..., 5])
    return out


def task_features(
    pos: torch.Tensor,
    service: torch.Tensor,
    remaining: torch.Tensor,
    world_size: float,
    time_scale: float,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``[..., 5]`` eq. 11 node features from task position (m), tau_req and tau_rem (s),
    written into ``out`` when given."""
    if out is None:
        out = torch.empty(*service.shape, TASK_FEATURES)
    torch.div(pos, world_size, out=out[..., 0:2])
    torch.div(service, time_scale, out=out[..., 2])
    torch.div(remaining, time_scale, out=out[..., 3])
    torch.div(remaining, service, out=out[..., 4])
    return out


def edge_features(delta: torch.Tensor, dist: torch.Tensor, obs_radius: float) -> torch.Tensor:
    """``[..., 3]`` eq. 12 edge features; ``delta = p_i - p_k``, ``dist = |delta|``.

    A slot with ``dist = inf`` (padding) gets all-zero features."""
    out = torch.empty(*dist.shape, EDGE_FEATURES)
    torch.div(delta, dist.unsqueeze(-1) + 1e-6, out=out[..., 0:2])
    torch.div(dist, obs_radius, out=out[..., 2])
    out[..., 2].nan_to_num_(posinf=0.0)
    return out

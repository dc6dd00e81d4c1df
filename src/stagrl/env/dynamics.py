"""Pure kinematics: the arrive controller and the integrator of eq. 4-5.

No tasks, no rewards. All functions are batched over any leading shape ``[..., 2]``.
"""

from __future__ import annotations

import torch

from stagrl.env.observation import _kernels, _use_kernels


def _per_row(limit: float | torch.Tensor) -> float | torch.Tensor:
    """A limit as it broadcasts against ``[..., 1]``: a float as is, a per-agent tensor
    ``[...]`` (the speed classes, ours) with a trailing axis."""
    return limit.unsqueeze(-1) if torch.is_tensor(limit) else limit


def clip_norm(x: torch.Tensor, limit: float | torch.Tensor) -> torch.Tensor:
    """Scale vectors ``[..., 2]`` whose magnitude exceeds ``limit`` (a float, or one per
    vector ``[..., 1]``) back onto it."""
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    return x * torch.clamp(limit / norm.clamp_min(1e-12), max=1.0)


def arrive_control(
    pos: torch.Tensor,
    vel: torch.Tensor,
    goal: torch.Tensor,
    v_max: float | torch.Tensor,
    a_max: float | torch.Tensor,
    dt: float,
) -> torch.Tensor:
    """Low-level control u (eq. 5's input) steering toward ``goal``.

    Desired velocity points at the goal with speed min(v_max, sqrt(2*a_max*d)) (the speed
    from which a full brake stops at the goal); u = (v_des - v)/dt, clipped to |u| <= a_max.
    """
    delta = goal - pos  # [..., 2]
    dist = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
    if torch.is_tensor(v_max):  # per-agent limits [...] (speed classes, ours)
        v_cap, a_lim = _per_row(v_max).expand_as(dist), _per_row(a_max)
    else:
        v_cap, a_lim = torch.full_like(dist, v_max), a_max
    speed = torch.minimum(torch.sqrt(2.0 * a_lim * dist), v_cap)
    v_des = delta * (speed / dist.clamp_min(1e-9))
    return clip_norm((v_des - vel) / dt, a_lim)


def integrate(
    pos: torch.Tensor,
    vel: torch.Tensor,
    goal: torch.Tensor,
    v_max: float | torch.Tensor,
    a_max: float | torch.Tensor,
    dt: float,
    arrival_radius: float,
    world_size: float,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of eq. 4-5 toward ``goal`` (see :func:`integrate_torch`), by the compiled
    kernel when numba is installed (``backend="auto"``) or by torch. ``v_max`` and
    ``a_max`` are floats, or (speed classes, ours) per-agent tensors ``[...]``, which torch
    integrates in every backend."""
    if torch.is_tensor(v_max):
        return integrate_torch(pos, vel, goal, v_max, a_max, dt, arrival_radius, world_size)
    if not _use_kernels(backend) or pos.dtype != torch.float32:
        return integrate_torch(pos, vel, goal, v_max, a_max, dt, arrival_radius, world_size)
    shape = pos.shape
    p, v, g = (x.reshape(-1, 2).contiguous() for x in (pos, vel, goal))
    new_pos, new_vel = torch.empty_like(p), torch.empty_like(v)
    arrived = torch.empty(p.shape[0], dtype=torch.bool)
    _kernels.integrate(
        p.numpy(),
        v.numpy(),
        g.numpy(),
        v_max,
        a_max,
        dt,
        arrival_radius,
        world_size,
        new_pos.numpy(),
        new_vel.numpy(),
        arrived.numpy(),
    )
    return new_pos.reshape(shape), new_vel.reshape(shape), arrived.reshape(shape[:-1])


def integrate_torch(
    pos: torch.Tensor,
    vel: torch.Tensor,
    goal: torch.Tensor,
    v_max: float | torch.Tensor,
    a_max: float | torch.Tensor,
    dt: float,
    arrival_radius: float,
    world_size: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of eq. 4-5 toward ``goal``; returns ``(pos, vel, arrived)``.

    eq. 4: p(t+1) = p(t) + v(t) dt (explicit Euler, as written);
    eq. 5: v(t+1) = clip(v(t) + u dt) with the clip on |v| <= v_max (the paper clips each
    component; see docs/paper-notes.md; ``v_max``, ``a_max``: floats or per-agent tensors
    ``[...]``). An agent that starts within ``arrival_radius`` of
    its goal, or whose straight path this step passes within it, is placed on the goal
    with zero velocity (``arrived``). Positions are kept inside the world.
    """
    delta = goal - pos  # [..., 2]
    disp = vel * dt  # eq. 4
    # closest approach of the segment pos -> pos + disp to the goal
    seg2 = (disp * disp).sum(-1)
    s = ((delta * disp).sum(-1) / seg2.clamp_min(1e-12)).clamp(0.0, 1.0)
    miss = delta - s.unsqueeze(-1) * disp
    arrived = (miss * miss).sum(-1) <= arrival_radius**2  # [...]

    u = arrive_control(pos, vel, goal, v_max, a_max, dt)
    new_vel = clip_norm(vel + u * dt, _per_row(v_max))  # eq. 5
    new_pos = (pos + disp).clamp(0.0, world_size)
    a = arrived.unsqueeze(-1)
    new_pos = torch.where(a, goal, new_pos)
    new_vel = torch.where(a, torch.zeros_like(new_vel), new_vel)
    return new_pos, new_vel, arrived

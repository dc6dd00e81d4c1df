"""What enters a ``SwarmEnv`` step, checked and turned into each agent's next target: local
actions (eq. 3), centralised assignments and their waypoints, idle points. Bad input is a
one-line ``ValueError`` that gives the expected and actual values."""

from __future__ import annotations

import torch

KEEP = -2  # step_global: leave the agent as it is
RELEASE = -1  # step_global: drop any travelling target and idle


def check_actions(actions, num_envs: int, num_agents: int) -> torch.Tensor:
    """``actions`` as a LongTensor ``[E, N]`` of integers."""
    actions = torch.as_tensor(actions)
    shape = (num_envs, num_agents)
    if tuple(actions.shape) != shape:
        raise ValueError(f"actions must have shape {list(shape)}, got {list(actions.shape)}")
    if actions.dtype.is_floating_point or actions.dtype == torch.bool:
        raise ValueError(f"actions must be integers, got {actions.dtype}")
    return actions.long()


def check_point(point, num_envs: int, num_agents: int, world_size: float) -> torch.Tensor:
    """``[E, N, 2]`` float32 idle points in metres (NaN = home), inside the world."""
    point = torch.as_tensor(point)
    shape = (num_envs, num_agents, 2)
    if tuple(point.shape) != shape or not point.dtype.is_floating_point:
        raise ValueError(
            f"waypoint points must be floats of shape {list(shape)}, got "
            f"{point.dtype} {list(point.shape)}"
        )
    point = point.float()
    given = ~torch.isnan(point)
    if bool((given & ((point < 0) | (point > world_size))).any()) or bool(
        (given[..., 0] != given[..., 1]).any()
    ):
        raise ValueError(
            f"waypoint points must lie in [0, {world_size}] m (both coordinates or NaN for home)"
        )
    return point


def local_targets(
    actions: torch.Tensor, obs: dict[str, torch.Tensor], count: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """Each agent's target task id ``[E, N]`` after the local ``actions [E, N]`` (eq. 3): a
    free agent's 0 idles (-1), ``k >= 1`` commits to slot k-1 of ``obs``; a committed
    agent keeps ``target``. ``count [E, N]``: each agent's observed slots."""
    free = obs["free"]
    bad = free & ((actions < 0) | (actions > count))
    if bool(bad.any()):
        ei, ai = (int(v) for v in bad.nonzero()[0])
        raise ValueError(
            f"action {int(actions[ei, ai])} out of range for env {ei} agent {ai}: "
            f"valid are 0..{int(count[ei, ai])}"
        )
    choose = free & (actions > 0)
    slot = torch.where(choose, actions - 1, 0).unsqueeze(-1)  # [E, N, 1]
    picked = (
        obs["task_id"].gather(-1, slot).squeeze(-1)
        if obs["task_id"].shape[-1]
        else torch.full_like(actions, -1)
    )
    return torch.where(choose, picked, torch.where(free, -1, target))


def global_targets(
    assignment: torch.Tensor,
    obs: dict[str, torch.Tensor],
    in_service: torch.Tensor,
    target: torch.Tensor,
) -> torch.Tensor:
    """Each agent's target task id ``[E, N]`` after a centralised ``assignment [E, N]``
    (column of ``obs["global_tasks"]``, ``RELEASE`` or ``KEEP``; see
    ``SwarmEnv.step_global``); agents in service keep ``target``."""
    width = obs["global_task_id"].shape[1]
    bad = (assignment >= width) | (assignment < KEEP)
    col = assignment.clamp(0, max(width - 1, 0))
    if width:
        gid = obs["global_task_id"].gather(1, col)  # [E, N]
        taken = obs["global_tasks"][..., 5].gather(1, col) > 0
        bad |= (assignment >= 0) & ((gid < 0) | taken)
    else:
        gid = torch.full_like(assignment, -1)
    bad &= ~in_service
    if bool(bad.any()):
        ei, ai = (int(v) for v in bad.nonzero()[0])
        raise ValueError(
            f"global assignment {int(assignment[ei, ai])} invalid for env {ei} agent {ai}:"
            f" expected -2, -1 or a column of an unserved task in 0..{width - 1}"
        )
    new_target = torch.where(assignment >= 0, gid, torch.where(assignment == RELEASE, -1, target))
    return torch.where(in_service, target, new_target)


def waypoint_agents(
    waypoint: torch.Tensor,
    assignment: torch.Tensor,
    in_service: torch.Tensor,
    task_count: torch.Tensor,
) -> torch.Tensor:
    """``[E, N]`` bool: the agents that fly toward a task id of ``waypoint [E, N]`` (-1
    none), which only a released agent may have; ``task_count [E]``: tasks per episode."""
    toward = (waypoint >= 0) & ~in_service  # [E, N]
    wrong = (waypoint >= 0) & (assignment != RELEASE)
    wrong |= (waypoint < -1) | (waypoint >= task_count.unsqueeze(1))
    if bool(wrong.any()):
        ei, ai = (int(v) for v in wrong.nonzero()[0])
        raise ValueError(
            f"waypoint {int(waypoint[ei, ai])} invalid for env {ei} agent {ai}: expected -1"
            f" or a task id in 0..{int(task_count[ei]) - 1} for a released agent"
        )
    return toward

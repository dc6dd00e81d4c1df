"""The imitation phase the PPO and MADDPG trainers share (``bc_teacher``,
``bc_iterations``): which fixed allocator teaches, and in how many of an iteration's envs
it acts (DAgger mixing)."""

from __future__ import annotations

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.policies.base import OwnSlotsPolicy, Policy


def imitation_teacher(name: str, relayed: bool, scenario: ScenarioConfig) -> Policy:
    """The imitation phase's teacher ``name``: a local allocator that reads only the
    observation the env already builds (its labels are actions of eq. 3); with ``relayed``
    False the relayed slots are hidden from it."""
    from stagrl.policies import make_policy

    teacher = make_policy(name, scenario)
    if teacher.mode != "local" or teacher.learned:
        raise ValueError(
            f"bc_teacher {name!r} must be a local, fixed allocator (e.g. least-slack, "
            "greedy-intent)"
        )
    if teacher.env_config(scenario) != scenario:
        raise ValueError(
            f"bc_teacher {name!r} reads an observation option the training scenario lacks; "
            "turn it on with --set (see its description)"
        )
    return teacher if relayed else OwnSlotsPolicy(teacher)


def dagger_teacher_envs(env: SwarmEnv, env_steps: int, bc_iterations: int) -> int | None:
    """How many of the envs the teacher acts in at the iteration after ``env_steps``
    (DAgger mixing: a share falling from 1 to 0 over the ``bc_iterations`` imitation
    iterations); None once imitation is over."""
    it = env_steps // (env.cfg.horizon * env.num_envs)
    if it >= bc_iterations:
        return None
    return round((1.0 - it / bc_iterations) * env.num_envs)

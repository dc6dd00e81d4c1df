"""Simulator throughput: agent-steps per second at several batch sizes (a benchmark, not a
test; numbers depend on the machine and on ``torch.get_num_threads()``).

``stagrl bench env`` times, for each E, one ``SwarmEnv.reset`` plus ``steps`` steps with
greedy actions (resetting again whenever the horizon is reached, inside the timing).
agent-steps = E x N x steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import torch

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.policies import apply, make_policy


def _time_one(config: ScenarioConfig, num_envs: int, steps: int, seed: int) -> tuple[float, float]:
    """Seconds for the first reset, and for reset + ``steps`` steps in all."""
    env = SwarmEnv(config, num_envs=num_envs, seed=seed)
    policy = make_policy("greedy", config)
    t0 = time.perf_counter()
    obs = env.reset()
    policy.reset(num_envs)
    t_reset = time.perf_counter() - t0
    for _ in range(steps):
        obs, _reward, done, _info = apply(env, policy, obs)
        if bool(done.all()):
            obs = env.reset()
            policy.reset(num_envs)
    return t_reset, time.perf_counter() - t0


def bench_env(
    num_envs: Sequence[int] = (1, 64, 256),
    steps: int = 300,
    num_agents: int = 30,
    arrival_rate: float = 0.6,
    seed: int = 0,
    print_fn: Callable[[str], None] | None = print,
) -> list[dict[str, float]]:
    """Time ``SwarmEnv(ScenarioConfig(num_agents, arrival_rate))`` with greedy actions.

    Returns one row per E: ``num_envs``, ``steps``, ``reset_s``, ``total_s`` (reset + steps)
    and ``agent_steps_per_s`` = E x N x steps / total_s; prints each row unless
    ``print_fn`` is None.
    """
    if not isinstance(steps, int) or isinstance(steps, bool) or steps <= 0:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    sizes = list(num_envs)
    if not sizes or any(not isinstance(e, int) or isinstance(e, bool) or e <= 0 for e in sizes):
        raise ValueError(f"num_envs must be positive integers, got {sizes!r}")
    config = ScenarioConfig(num_agents=num_agents, arrival_rate=arrival_rate)
    say = print_fn if print_fn is not None else (lambda _line: None)
    with torch.inference_mode():
        _time_one(config, 1, min(steps, 10), seed)  # warm-up: first-call overheads
        say(
            f"SwarmEnv N={config.num_agents} lambda={config.arrival_rate:g} "
            f"horizon={config.horizon}, greedy actions, {steps} steps, "
            f"torch {torch.__version__} threads={torch.get_num_threads()}"
        )
        say(f"{'E':>6} {'reset s':>9} {'total s':>9} {'agent-steps/s':>15}")
        rows = []
        for e in sizes:
            t_reset, total = _time_one(config, e, steps, seed)
            rate = e * config.num_agents * steps / total
            rows.append(
                {
                    "num_envs": e,
                    "steps": steps,
                    "reset_s": t_reset,
                    "total_s": total,
                    "agent_steps_per_s": rate,
                }
            )
            say(f"{e:>6} {t_reset:>9.3f} {total:>9.3f} {rate:>15,.0f}")
    return rows


def bench_policy(
    name: str = "stagrl",
    num_agents: int = 60,
    arrival_rate: float = 0.6,
    warmup_steps: int = 100,
    repeats: int = 200,
    checkpoint: str | None = None,
    seed: int = 0,
    print_fn: Callable[[str], None] | None = print,
) -> dict[str, float]:
    """Decision latency: one ``act`` for ONE env (all its agents), after ``warmup_steps``
    greedy steps so the observation is realistic. Times ``repeats`` calls on that same
    observation (the recurrent state advances each call) and reports p50/p90 in ms."""
    if not isinstance(repeats, int) or isinstance(repeats, bool) or repeats <= 0:
        raise ValueError(f"repeats must be a positive integer, got {repeats!r}")
    config = ScenarioConfig(num_agents=num_agents, arrival_rate=arrival_rate)
    kwargs = {"checkpoint": checkpoint} if checkpoint is not None else {}
    policy = make_policy(name, config, **kwargs)
    env = SwarmEnv(policy.env_config(config), num_envs=1, seed=seed)
    greedy = make_policy("greedy", config)
    with torch.inference_mode():
        obs = env.reset()
        for _ in range(warmup_steps):
            obs, *_ = apply(env, greedy, obs)
        policy.reset(1, [seed])
        times = []
        for _ in range(repeats + 10):
            t0 = time.perf_counter()
            policy.act(obs)
            times.append(time.perf_counter() - t0)
    ms = sorted(1000.0 * t for t in times[10:])  # the first calls warm caches up
    row = {
        "p50_ms": ms[len(ms) // 2],
        "p90_ms": ms[int(0.9 * (len(ms) - 1))],
        "observed_k": int(obs["task_mask"].shape[-1]),
    }
    if print_fn is not None:
        print_fn(
            f"{name}: one env, N={num_agents}, lambda={arrival_rate:g}, K={row['observed_k']} "
            f"observed slots, torch threads={torch.get_num_threads()}: "
            f"p50 {row['p50_ms']:.2f} ms, p90 {row['p90_ms']:.2f} ms over {repeats} calls"
        )
    return row

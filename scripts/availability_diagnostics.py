"""Where the availability-aware allocators gain and lose: a markdown table of per-step
diagnostics on stdout.

    python scripts/availability_diagnostics.py --rate 0.8 --episodes 50 \\
        --policy hungarian-dl --policy hungarian-eta --policy rolling-vrptw

Runs each allocator on the same held-out episodes (seeds 1,000,000 ...) and prints, per
allocator, mean over episodes of:

- ``tcr``, ``art`` (s), as `stagrl evaluate`;
- ``assign`` (s): arrival -> first step any agent targets the task, over completed tasks;
- ``idle %``: agent-steps with no target and not in service (agents flying home);
- ``reserved``: tasks per episode that were at some step matched to an agent still in
  service (``hungarian-eta``'s reservations; ``rolling-vrptw``: the first task of a busy
  agent's route), and what became of them: ``by it %`` served by that agent, ``other %``
  served by another, ``expired %``;
- ``waited`` (s): for tasks served by the agent that reserved them, arrival -> service
  start;
- ``changed %`` (``greedy-eta`` only): of the free agents' decisions, those that differ
  from ``greedy-intent``'s on the same observation (the ``service_intent`` rule at work);
- ``seconds``: wall time of the run; ``solve ms``, ``capped`` (``rolling-vrptw`` only):
  mean wall time of one re-plan's solve and how many solves the time limit cut.

``--set KEY=VALUE`` overrides any other ScenarioConfig field (e.g. ``horizon=50``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

import numpy as np
import torch
from _common import UsageError, add_scenario, parser, run, scenario

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.env.tasks import COMPLETED, EXPIRED
from stagrl.policies import make_policy


def _reservations(policy, obs) -> list[tuple[int, int, int]]:
    """(env, task id, agent) for each task matched to an agent in service this step."""
    busy = obs["in_service"].numpy()
    out = []
    if hasattr(policy, "reserved"):  # hungarian-eta: reserved columns
        gid = obs["global_task_id"].numpy()
        for e, i in zip(*np.nonzero(busy & (policy.reserved >= 0)), strict=True):
            out.append((int(e), int(gid[e, policy.reserved[e, i]]), int(i)))
    elif hasattr(policy, "routes"):  # rolling-vrptw: a busy agent's next route task
        for e, i in zip(*np.nonzero(busy), strict=True):
            route = policy.routes[e][i]
            if route:
                out.append((int(e), int(route[0]), int(i)))
    return out


def diagnose(
    name: str, cfg: ScenarioConfig, episodes: int, seed: int, **options
) -> dict[str, float]:
    policy = make_policy(name, cfg, **options)
    env = SwarmEnv(policy.env_config(cfg), num_envs=episodes)
    obs = env.reset(seeds=list(range(seed, seed + episodes)))
    policy.reset(episodes, env.seeds)
    m = env.num_task_slots
    first = torch.full((episodes, m), float("inf"))  # [E, M] first time targeted
    idle = busy = 0.0
    reserved: dict[tuple[int, int], int] = {}
    base = make_policy("greedy-intent", cfg) if name == "greedy-eta" else None
    changed = decisions = 0
    t0 = time.perf_counter()
    with torch.inference_mode():
        for _ in range(cfg.horizon):
            acts = policy.act(obs)
            if base is not None:
                free = obs["free"]
                changed += int(((acts != base.act(obs)) & free).sum())
                decisions += int(free.sum())
            for e, k, i in _reservations(policy, obs):
                reserved[(e, k)] = i
            obs, _, done, info = (
                env.step_global(acts) if policy.mode == "global" else env.step(acts)
            )
            tgt = obs["target"]
            has = tgt >= 0
            tt = torch.where(has, torch.tensor(env.t), torch.tensor(float("inf")))
            first.scatter_reduce_(1, tgt.clamp_min(0), tt, reduce="amin")
            idle += float((~has & ~obs["in_service"]).sum())
            busy += float(tgt.numel())
    seconds = time.perf_counter() - t0
    solver = {"solve ms": float("nan"), "capped": float("nan")}
    if hasattr(policy, "solver_stats"):  # rolling-vrptw: mean solve time, capped solves
        stats = policy.solver_stats()
        solver = {"solve ms": 1000 * stats["solve_seconds"], "capped": stats["hit_time_limit"]}
    ep = info["episode"]
    done_ = env.status == COMPLETED
    arrival = env.tasks.arrival
    assign = torch.where(done_, (first - arrival).clamp_min(0), torch.nan)
    by_it = other = expired = 0
    waited = []
    for (e, k), i in reserved.items():
        if int(env.status[e, k]) == EXPIRED:
            expired += 1
        elif int(env.server[e, k]) == i:
            by_it += 1
            waited.append(float(env.start_time[e, k] - arrival[e, k]))
        elif int(env.server[e, k]) >= 0:
            other += 1
    total = max(len(reserved), 1)
    return {
        "tcr": float(ep["tcr"].nanmean()),
        "art": float(ep["art"].nanmean()),
        "assign": float(torch.nanmean(assign)),
        "idle %": 100 * idle / busy,
        "reserved": len(reserved) / episodes,
        "by it %": 100 * by_it / total,
        "other %": 100 * other / total,
        "expired %": 100 * expired / total,
        "waited": float(np.mean(waited)) if waited else float("nan"),
        "changed %": 100 * changed / decisions if decisions else float("nan"),
        "seconds": seconds,
        **solver,
    }


def main(argv: Sequence[str] | None = None) -> None:
    p = parser(__file__, __doc__)
    p.add_argument("--policy", action="append", required=True)
    add_scenario(p)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1_000_000)
    p.add_argument("--opt", action="append", default=[], help="KEY=INT option of the last --policy")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = scenario(args)
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    try:
        options = dict((k, int(v)) for k, v in (o.split("=") for o in args.opt))
    except ValueError:
        raise UsageError(f"--opt expects KEY=INT, got {args.opt}") from None
    rows = {}
    for i, n in enumerate(args.policy):
        opts = options if i == len(args.policy) - 1 else {}
        label = n + "".join(f" {k}={v}" for k, v in opts.items())
        rows[label] = diagnose(n, cfg, args.episodes, args.seed, **opts)
    keys = list(next(iter(rows.values())))
    print(
        f"N = {cfg.num_agents}, λ = {cfg.arrival_rate:g}, {args.episodes} episodes from {args.seed}"
    )
    print("| allocator | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for n, r in rows.items():
        print(f"| {n} | " + " | ".join(f"{r[k]:.1f}" for k in keys) + " |")


if __name__ == "__main__":
    sys.exit(run(main))

"""``stagrl bench``: simulator, decision-latency and training-throughput benchmarks."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import torch

from stagrl.algorithms import ALGORITHMS
from stagrl.cli.common import check_policies, check_positive, parse_set
from stagrl.config import ScenarioConfig
from stagrl.limits import check_memory, check_time, env_bytes
from stagrl.policies import POLICIES
from stagrl.reports.bench_record import (
    DEFAULT_BENCH_DATA,
    append_record,
    load_average,
    make_record,
)


def add_parser(sub: Any) -> None:
    bn = sub.add_parser("bench", help="benchmarks")
    bsub = bn.add_subparsers(dest="target", required=True, metavar="TARGET")
    for add in (_add_env_parser, _add_policy_parser, _add_evaluate_parser, _add_train_parser):
        add(bsub)
    for parser in bsub.choices.values():
        parser.add_argument(
            "--record",
            type=Path,
            default=None,
            metavar="FILE",
            help="append the result, with the command, time, commit and load average, to "
            f"the JSON-lines FILE (docs/performance.md is made from {DEFAULT_BENCH_DATA})",
        )


def _add_env_parser(bsub: Any) -> None:
    be = bsub.add_parser(
        "env",
        help="simulator agent-steps/s with greedy actions; with several --agents, the cost "
        "per agent-step as the fleet grows (scaled scenarios, relay on and off)",
    )
    be.add_argument(
        "--num-envs",
        type=int,
        nargs="+",
        default=[1, 64, 256],
        metavar="E",
        help="batch sizes to time (default 1 64 256)",
    )
    be.add_argument("--steps", type=int, default=300, metavar="K", help="steps per size")
    be.add_argument(
        "--agents",
        type=int,
        nargs="+",
        default=[30],
        metavar="N",
        help="number of UAVs; several: µs per agent-step for each N on the scaled scenario "
        "(world 2000 sqrt(N/30) m, arrival rate --rate x N/30, E = --env-agents // N), "
        "relay off and on, with peak RSS and bytes per agent and the ratio to N = 30",
    )
    be.add_argument(
        "--rate", type=float, default=0.6, metavar="L", help="arrival rate (at N = 30 if scaled)"
    )
    be.add_argument(
        "--policy",
        default=None,
        metavar="NAME",
        help="allocator whose actions step the env (greedy; least-cost-reach with several "
        "--agents); one N: on the scenario its env_config asks for (least-cost-reach: relay)",
    )
    be.add_argument(
        "--env-agents",
        type=int,
        default=7680,
        metavar="EN",
        help="with several --agents: envs x agents per row (7680: E = 256 at N = 30)",
    )
    be.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|FILE",
        help="a scenario preset or TOML file with features of ours (e.g. suite/all): time it "
        "without its features, then with them, in the same run, and print the ratio "
        "(one --agents; --agents and --rate are the scenario's)",
    )
    be.add_argument(
        "--torchrl",
        action="store_true",
        help="also time the batched TorchRL env on the same actions (needs stagrl[torchrl])",
    )


def _add_policy_parser(bsub: Any) -> None:
    bp = bsub.add_parser("policy", help="decision latency of one act() for one env")
    bp.add_argument("--policy", default="stagrl", metavar="NAME", help="allocator (stagrl)")
    bp.add_argument("--agents", type=int, default=60, metavar="N", help="number of UAVs (60)")
    bp.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate")
    bp.add_argument("--repeats", type=int, default=200, metavar="K", help="timed calls")
    bp.add_argument("--checkpoint", default=None, metavar="PATH", help="learned checkpoint")


def _add_evaluate_parser(bsub: Any) -> None:
    bv = bsub.add_parser(
        "evaluate",
        help="evaluation cost of allocators in us per agent-step, beside least-cost-reach's",
    )
    bv.add_argument(
        "--policy", dest="policies", action="append", default=None, metavar="NAME",
        help="allocator to time, repeatable (default stagrl-complete)",
    )  # fmt: skip
    bv.add_argument("--baseline", default="least-cost-reach", metavar="NAME",
                    help="allocator the ratios are to (least-cost-reach)")  # fmt: skip
    bv.add_argument("--episodes", type=int, default=20, metavar="K", help="timed episodes (20)")
    bv.add_argument("--agents", type=int, default=30, metavar="N", help="number of UAVs (30)")
    bv.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate (0.6)")
    bv.add_argument("--num-envs", type=int, default=250, metavar="E", help="batch size (250)")
    bv.add_argument(
        "--reference", action="store_true",
        help="also time each learned allocator with its reference forward (packed=False)",
    )  # fmt: skip


def _add_train_parser(bsub: Any) -> None:
    bt = bsub.add_parser(
        "train", help="end-to-end training throughput and its split, beside the simulator's"
    )
    bt.add_argument("algo", metavar="ALGO", help="stagrl, mappo or maddpg")
    bt.add_argument("--num-envs", type=int, default=None, metavar="E", help="envs per iteration")
    bt.add_argument(
        "--recipe", default=None, metavar="NAME",
        help="stagrl train --recipe NAME's settings (PPO iterations only: bc_iterations=0)",
    )  # fmt: skip
    bt.add_argument("--iterations", type=int, default=3, metavar="K", help="timed iterations (3)")
    bt.add_argument("--agents", type=int, default=30, metavar="N", help="number of UAVs")
    bt.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate")
    bt.add_argument(
        "--set", dest="changes", action="append", default=[], metavar="KEY=VALUE",
        help="trainer config field (PPOConfig / MADDPGConfig), repeatable",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    started, load = time.time(), load_average()
    if args.record is not None and args.record.is_dir():
        raise ValueError(f"--record {args.record}: is a folder, not a file")
    bench, rows = _run(args)
    if args.record is not None:
        params = vars(args)
        record = make_record(
            bench, getattr(args, "argv", []), params, rows if isinstance(rows, list) else [rows],
            load, started, torch.get_num_threads(),
        )  # fmt: skip
        append_record(args.record, record)
        print(f"recorded in {args.record}")
    return 0


def _run(args: argparse.Namespace) -> tuple[str, list | dict]:
    """Run the benchmark ``args`` name: (its record name, its rows)."""
    from stagrl.benchmarks.bench import bench_env, bench_evaluate, bench_policy, bench_train

    if args.target == "evaluate":
        policies = args.policies or ["stagrl-complete"]
        check_policies([args.baseline, *policies])
        check_positive(args, "--episodes", "--num-envs", "--agents")
        config = ScenarioConfig(num_agents=args.agents, arrival_rate=args.rate)
        batch = min(args.num_envs, args.episodes)
        check_memory({"--num-envs": env_bytes(batch, config)}, f"--num-envs {args.num_envs}")
        return "evaluate", bench_evaluate(
            policies, args.baseline, args.episodes, args.agents, args.rate, args.num_envs,
            args.reference,
        )  # fmt: skip

    if args.target == "train":
        if args.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {args.algo!r}; known: {', '.join(ALGORITHMS)}")
        check_positive(args, "--num-envs", "--iterations", "--agents")
        return "train", bench_train(
            args.algo, args.num_envs, args.iterations, args.agents, args.rate,
            parse_set(args.changes), recipe=args.recipe,
        )  # fmt: skip
    if args.target == "policy":
        check_policies([args.policy])
        if args.checkpoint is not None and not POLICIES[args.policy].learned:
            raise ValueError(f"--checkpoint applies to a learned policy, not {args.policy}")
        check_positive(args, "--repeats", "--agents")
        config = ScenarioConfig(num_agents=args.agents, arrival_rate=args.rate)
        check_memory({"--agents or --rate": env_bytes(1, config)}, "this benchmark")
        return "policy", bench_policy(
            args.policy, args.agents, args.rate, repeats=args.repeats, checkpoint=args.checkpoint
        )
    if args.torchrl:
        import importlib.util

        if importlib.util.find_spec("torchrl") is None:
            raise ValueError("--torchrl needs the torchrl package: pip install 'stagrl[torchrl]'")
    if any(n <= 0 for n in args.agents):
        raise ValueError(f"--agents must be positive integers, got {args.agents}")
    check_positive(args, "--steps")
    if args.scenario is not None:
        return _run_features(args)
    if len(args.agents) > 1:
        return _run_scale(args)
    policy = args.policy or "greedy"
    check_policies([policy])
    config = ScenarioConfig(num_agents=args.agents[0], arrival_rate=args.rate)
    for e in args.num_envs:
        if e <= 0:
            raise ValueError(f"--num-envs must be positive integers, got {e}")
        check_memory({"--num-envs": env_bytes(e, config)}, f"--num-envs {e}")
        work = float(e) * args.steps * config.num_agents
        check_time(work, f"--num-envs {e}", "--num-envs or --steps")
    return "env", bench_env(
        num_envs=args.num_envs,
        steps=args.steps,
        num_agents=args.agents[0],
        arrival_rate=args.rate,
        torchrl=args.torchrl,
        policy=policy,
    )


def _run_features(args: argparse.Namespace) -> tuple[str, list]:
    from stagrl.benchmarks.bench_features import bench_env_features
    from stagrl.cli.common import _scenario_fields
    from stagrl.policies.base import check_supports

    if len(args.agents) > 1 or args.torchrl:
        raise ValueError("--scenario times one scenario: no several --agents, no --torchrl")
    config = ScenarioConfig.from_dict(_scenario_fields(args.scenario))
    policy = args.policy or "greedy"
    check_policies([policy])
    check_supports(POLICIES[policy], config)
    for e in args.num_envs:
        if e <= 0:
            raise ValueError(f"--num-envs must be positive integers, got {e}")
        check_memory({"--num-envs": env_bytes(e, config)}, f"--num-envs {e}")
        check_time(2.0 * e * args.steps * config.num_agents, f"--num-envs {e}", "--steps")
    return "features", bench_env_features(config, args.num_envs, args.steps, policy=policy)


def _run_scale(args: argparse.Namespace) -> tuple[str, list]:
    from stagrl.benchmarks.bench import bench_env_scale, scaled_config

    policy = args.policy or "least-cost-reach"
    check_policies([policy])
    if args.env_agents <= 0:
        raise ValueError(f"--env-agents must be a positive integer, got {args.env_agents}")
    if args.steps <= 0:
        raise ValueError(f"--steps must be a positive integer, got {args.steps}")
    if args.torchrl:
        raise ValueError("--torchrl times one N: give a single --agents")
    for n in args.agents:
        scaled_config(n, args.rate)  # a bad --rate fails here, with the field's message
        e = max(1, args.env_agents // n)
        check_time(float(e) * args.steps * n * 2, f"--agents {n}", "--env-agents or --steps")
    return "scale", bench_env_scale(
        args.agents, steps=args.steps, env_agents=args.env_agents, arrival_rate=args.rate,
        policy=policy,
    )  # fmt: skip

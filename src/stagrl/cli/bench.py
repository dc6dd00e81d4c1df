"""``stagrl bench``: simulator, decision-latency and training-throughput benchmarks."""

from __future__ import annotations

import argparse
from typing import Any

from stagrl.algorithms import ALGORITHMS
from stagrl.cli.common import check_policies, check_positive, parse_set
from stagrl.config import ScenarioConfig
from stagrl.limits import check_memory, check_time, env_bytes
from stagrl.policies import POLICIES


def add_parser(sub: Any) -> None:
    bn = sub.add_parser("bench", help="benchmarks")
    bsub = bn.add_subparsers(dest="target", required=True, metavar="TARGET")
    be = bsub.add_parser("env", help="simulator agent-steps/s with greedy actions")
    be.add_argument(
        "--num-envs",
        type=int,
        nargs="+",
        default=[1, 64, 256],
        metavar="E",
        help="batch sizes to time (default 1 64 256)",
    )
    be.add_argument("--steps", type=int, default=300, metavar="K", help="steps per size")
    be.add_argument("--agents", type=int, default=30, metavar="N", help="number of UAVs")
    be.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate")
    be.add_argument(
        "--torchrl",
        action="store_true",
        help="also time the batched TorchRL env on the same actions (needs stagrl[torchrl])",
    )
    bp = bsub.add_parser("policy", help="decision latency of one act() for one env")
    bp.add_argument("--policy", default="stagrl", metavar="NAME", help="allocator (stagrl)")
    bp.add_argument("--agents", type=int, default=60, metavar="N", help="number of UAVs (60)")
    bp.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate")
    bp.add_argument("--repeats", type=int, default=200, metavar="K", help="timed calls")
    bp.add_argument("--checkpoint", default=None, metavar="PATH", help="learned checkpoint")
    bt = bsub.add_parser(
        "train", help="end-to-end training throughput and its split, beside the simulator's"
    )
    bt.add_argument("algo", metavar="ALGO", help="stagrl, mappo or maddpg")
    bt.add_argument("--num-envs", type=int, default=None, metavar="E", help="envs per iteration")
    bt.add_argument("--iterations", type=int, default=3, metavar="K", help="timed iterations (3)")
    bt.add_argument("--agents", type=int, default=30, metavar="N", help="number of UAVs")
    bt.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate")
    bt.add_argument(
        "--set", dest="changes", action="append", default=[], metavar="KEY=VALUE",
        help="trainer config field (PPOConfig / MADDPGConfig), repeatable",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from stagrl.experiments.bench import bench_env, bench_policy, bench_train

    if args.target == "train":
        if args.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {args.algo!r}; known: {', '.join(ALGORITHMS)}")
        check_positive(args, "--num-envs", "--iterations", "--agents")
        bench_train(
            args.algo, args.num_envs, args.iterations, args.agents, args.rate,
            parse_set(args.changes),
        )  # fmt: skip
        return 0
    if args.target == "policy":
        check_policies([args.policy])
        if args.checkpoint is not None and not POLICIES[args.policy].learned:
            raise ValueError(f"--checkpoint applies to a learned policy, not {args.policy}")
        check_positive(args, "--repeats", "--agents")
        config = ScenarioConfig(num_agents=args.agents, arrival_rate=args.rate)
        check_memory({"--agents or --rate": env_bytes(1, config)}, "this benchmark")
        bench_policy(
            args.policy, args.agents, args.rate, repeats=args.repeats, checkpoint=args.checkpoint
        )
        return 0
    if args.torchrl:
        import importlib.util

        if importlib.util.find_spec("torchrl") is None:
            raise ValueError("--torchrl needs the torchrl package: pip install 'stagrl[torchrl]'")
    check_positive(args, "--steps")
    config = ScenarioConfig(num_agents=args.agents, arrival_rate=args.rate)
    for e in args.num_envs:
        if e <= 0:
            raise ValueError(f"--num-envs must be positive integers, got {e}")
        check_memory({"--num-envs": env_bytes(e, config)}, f"--num-envs {e}")
        check_time(float(e) * args.steps * args.agents, f"--num-envs {e}", "--num-envs or --steps")
    bench_env(
        num_envs=args.num_envs,
        steps=args.steps,
        num_agents=args.agents,
        arrival_rate=args.rate,
        torchrl=args.torchrl,
    )
    return 0

"""``stagrl render``: write a GIF of one episode."""

from __future__ import annotations

import argparse
from typing import Any

from stagrl.cli.common import (
    add_learned_args,
    add_scenario_args,
    add_scenario_file_arg,
    build_config,
    check_out_path,
    check_policies,
    fields_epilog,
    learned_kwargs,
    out_file,
    progress_mode,
)
from stagrl.experiments.evaluate import EVAL_SEED
from stagrl.limits import check_evaluation
from stagrl.policies import POLICIES, check_supports, make_policy


def add_parser(sub: Any) -> None:
    rd = sub.add_parser(
        "render",
        help="write a GIF of one episode",
        epilog=fields_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rd.add_argument(
        "--policy", required=True, metavar="NAME", help=f"allocator: one of {', '.join(POLICIES)}"
    )
    rd.add_argument("--out", required=True, type=out_file, metavar="PATH", help="output GIF")
    add_learned_args(rd)
    add_scenario_args(rd)
    add_scenario_file_arg(rd)
    rd.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED,
        metavar="S",
        help=f"episode seed (default {EVAL_SEED})",
    )
    rd.add_argument(
        "--steps",
        type=int,
        default=None,
        metavar="K",
        help="stop after K steps (default: the whole horizon)",
    )
    rd.add_argument("--fps", type=int, default=8, metavar="F", help="frames per second")
    rd.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    config = build_config(args)
    check_policies([args.policy])
    check_supports(POLICIES[args.policy], config)  # a scenario feature it does not handle
    check_evaluation(config, 1, 1, what="this episode")
    policy = make_policy(
        args.policy, config, **learned_kwargs(args, [args.policy]).get(args.policy, {})
    )
    if args.steps is not None and args.steps <= 0:
        raise ValueError(f"--steps must be a positive integer, got {args.steps}")
    if args.fps <= 0:
        raise ValueError(f"--fps must be a positive integer, got {args.fps}")
    check_out_path(args.out, "--out")
    try:
        from stagrl.env.render import render_episode
    except ImportError as exc:
        raise ValueError(f"rendering is unavailable: {exc}") from exc
    try:
        info = render_episode(
            config,
            policy,
            args.seed,
            args.out,
            max_steps=args.steps,
            fps=args.fps,
            progress=progress_mode(args),
        )
    except OSError as exc:
        raise ValueError(f"cannot write --out {args.out}: {exc}") from exc
    print(f"wrote {args.out}")
    for key, value in (info or {}).items():
        if isinstance(value, float):
            print(f"  {key}: {value:.2f}")
        elif isinstance(value, int | str | bool):
            print(f"  {key}: {value}")
    return 0

"""``stagrl suite``: the registered allocators on every ``suite/*`` scenario preset, in one
table (markdown and CSV)."""

from __future__ import annotations

import argparse
import time
from typing import Any

from stagrl.cli.common import (
    check_out_dir,
    check_policies,
    check_positive,
    out_dir,
    progress_mode,
)
from stagrl.experiments.evaluate import EVAL_SEED


def add_parser(sub: Any) -> None:
    from stagrl.experiments.suite import suite_policies, suite_presets

    su = sub.add_parser(
        "suite",
        help="the allocators on every suite/* scenario preset, in one table",
        description="Evaluate each allocator on every suite preset "
        f"({', '.join(suite_presets())}; docs/scenario.md) whose features it handles, on "
        "the same episodes, and print one table of TCR, completed/arrived and ACR with 95% "
        "CIs; an allocator that does not handle a preset's feature is listed as refused.",
    )
    su.add_argument(
        "--policy",
        action="append",
        default=None,
        metavar="NAME",
        help=f"allocator (repeatable; default: {', '.join(suite_policies())})",
    )
    su.add_argument(
        "--episodes", type=int, default=20, metavar="K", help="episodes per cell (default 20)"
    )
    su.add_argument(
        "--seed", type=int, default=EVAL_SEED, metavar="S",
        help=f"first episode seed (default {EVAL_SEED})",
    )  # fmt: skip
    su.add_argument(
        "--num-envs", type=int, default=250, metavar="E",
        help="episodes run side by side (default 250)",
    )  # fmt: skip
    su.add_argument(
        "--out",
        type=out_dir,
        default=None,
        metavar="DIR",
        help="also write DIR/suite.md and DIR/suite.csv (atomically)",
    )
    su.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from stagrl.experiments.suite import format_csv, format_markdown, run_suite
    from stagrl.utils import atomic_write

    if args.policy:
        check_policies(args.policy)
    check_positive(args, "--episodes", "--num-envs")
    check_positive(args, "--seed", zero=True)
    if args.out is not None:
        check_out_dir(args.out)
    t0 = time.perf_counter()
    rows = run_suite(args.policy, args.episodes, args.seed, args.num_envs, progress_mode(args))
    table = format_markdown(rows, args.episodes, args.seed)
    print(table)
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    if args.out is not None:
        for name, text in (("suite.md", table + "\n"), ("suite.csv", format_csv(rows))):
            atomic_write(args.out / name, lambda fh, text=text: fh.write(text))
        print(f"wrote {args.out / 'suite.md'} and {args.out / 'suite.csv'}")
    return 0

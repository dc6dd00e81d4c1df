"""``stagrl plot``: figures from training logs."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from stagrl.cli.common import check_out_path, parse_value


def add_parser(sub: Any) -> None:
    pl = sub.add_parser("plot", help="figures from training logs")
    psub = pl.add_subparsers(dest="figure", required=True, metavar="FIGURE")
    pt = psub.add_parser("training", help="TCR against training wall time")
    pt.add_argument("runs", nargs="+", metavar="RUN", help="run folders (with progress.csv)")
    pt.add_argument("--out", required=True, type=Path, metavar="PNG", help="output image")
    pt.add_argument("--label", action="append", default=None, help="legend label per run")
    pt.add_argument(
        "--reference",
        action="append",
        default=[],
        metavar="NAME=TCR",
        help="horizontal reference line, e.g. hungarian=70.7 (repeatable)",
    )
    pt.add_argument(
        "--x", choices=("wall", "env_steps", "both"), default="wall",
        help="x-axis: training wall time, env steps, or both side by side (default wall)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from stagrl.experiments.plots import training_curve

    refs = {}
    for item in args.reference:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--reference expects NAME=TCR, got {item!r}")
        number = parse_value(value)
        if not isinstance(number, int | float) or isinstance(number, bool):
            raise ValueError(f"--reference {item}: TCR must be a number, got {value!r}")
        refs[name] = float(number)
    check_out_path(args.out, "--out")
    path = training_curve(args.runs, args.out, labels=args.label, references=refs, x=args.x)
    print(f"wrote {path}")
    return 0

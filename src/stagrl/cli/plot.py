"""``stagrl plot``: figures from training logs."""

from __future__ import annotations

import argparse
from typing import Any

from stagrl.cli.common import check_out_path, out_file, parse_value


def add_parser(sub: Any) -> None:
    pl = sub.add_parser("plot", help="figures from training logs")
    psub = pl.add_subparsers(dest="figure", required=True, metavar="FIGURE")
    pt = psub.add_parser("training", help="TCR against training wall time")
    pt.add_argument("runs", nargs="+", metavar="RUN", help="run folders (with progress.csv)")
    pt.add_argument("--out", required=True, type=out_file, metavar="PNG", help="output image")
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

    ps = psub.add_parser(
        "seeds", help="held-out TCR of each recipe's training seeds: mean and band"
    )
    ps.add_argument(
        "--group",
        action="append",
        required=True,
        metavar="LABEL=RUN,RUN,...",
        help="one recipe's seed run folders (repeatable)",
    )
    ps.add_argument("--out", required=True, type=out_file, metavar="PNG", help="output image")
    ps.add_argument(
        "--reference", action="append", default=[], metavar="NAME=VALUE",
        help="horizontal reference line (repeatable)",
    )  # fmt: skip
    ps.add_argument(
        "--metric", choices=tuple(SEED_METRICS), default="tcr",
        help="held-out measure on the y-axis: tcr (default) or completion_rate "
        "(completed/arrived)",
    )  # fmt: skip


# stagrl plot seeds --metric: the progress.csv column of each choice
SEED_METRICS = {"tcr": "eval/tcr", "completion_rate": "eval/completion_rate"}


def _references(items) -> dict[str, float]:
    """``NAME=VALUE`` reference lines as ``{NAME: VALUE}``."""
    refs = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--reference expects NAME=VALUE, got {item!r}")
        number = parse_value(value)
        if not isinstance(number, int | float) or isinstance(number, bool):
            raise ValueError(f"--reference {item}: the value must be a number, got {value!r}")
        refs[name] = float(number)
    return refs


def run(args: argparse.Namespace) -> int:
    if args.figure == "seeds":
        from stagrl.reports.plots import seed_bands

        groups = {}
        for item in args.group:
            label, sep, runs = item.partition("=")
            if not sep or not runs:
                raise ValueError(f"--group expects LABEL=RUN,RUN,..., got {item!r}")
            groups[label] = runs.split(",")
        refs = _references(args.reference)
        check_out_path(args.out, "--out")
        path = seed_bands(groups, args.out, references=refs, metric=SEED_METRICS[args.metric])
        print(f"wrote {path}")
        return 0
    from stagrl.reports.plots import training_curve

    refs = _references(args.reference)
    check_out_path(args.out, "--out")
    path = training_curve(args.runs, args.out, labels=args.label, references=refs, x=args.x)
    print(f"wrote {path}")
    return 0

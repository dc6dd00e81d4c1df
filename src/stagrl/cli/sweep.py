"""``stagrl sweep train``: several training seeds of one run, resumable."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from stagrl.cli.common import check_out_dir, check_positive, out_dir


def add_parser(sub: Any) -> None:
    sw = sub.add_parser("sweep", help="several training seeds of one run (local or Ray)")
    ssub = sw.add_subparsers(dest="sweep", required=True, metavar="KIND")
    st = ssub.add_parser(
        "train",
        help="train one run's seeds side by side; rerun the command to resume",
        description="Train every --seeds seed with the `stagrl train` arguments after `--`, "
        "into OUT/seed-S (resumed when it holds a checkpoint); each seed's output goes to "
        "OUT/seed-S.log. Example: stagrl sweep train --seeds 0 1 2 --out runs/ours -- "
        "stagrl --recipe ours --minutes 60",
    )
    st.add_argument("--seeds", type=int, nargs="+", required=True, metavar="S")
    st.add_argument("--out", type=out_dir, required=True, metavar="DIR", help="sweep folder")
    st.add_argument(
        "--workers", type=int, default=1, metavar="W", help="local processes at a time (1)"
    )
    st.add_argument(
        "--ray", default=None, metavar="ADDRESS", help="run each seed as a Ray task ('auto')"
    )
    st.add_argument("train_args", nargs=argparse.REMAINDER, metavar="-- TRAIN_ARGS")


def run(args: argparse.Namespace) -> int:
    from stagrl.cli import build_parser
    from stagrl.experiments.seed_sweep import sweep_train

    train_args = list(args.train_args)
    if train_args[:1] == ["--"]:
        train_args = train_args[1:]
    if not train_args:
        raise ValueError("sweep train: give the `stagrl train` arguments after --")
    check_positive(args, "--workers")
    check_out_dir(args.out)
    # the train arguments are checked here, before any process starts
    build_parser().parse_args(["train", *train_args, "--out", str(args.out / "seed-0")])
    status = sweep_train(
        train_args, args.seeds, args.out, args.workers, args.ray, args.threads,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )  # fmt: skip
    failed = {s: rc for s, rc in status.items() if rc != 0}
    if failed:
        raise ValueError(f"sweep train: seeds {sorted(failed)} failed; see OUT/seed-S.log")
    print(f"trained seeds {sorted(status)} into {args.out}")
    return 0

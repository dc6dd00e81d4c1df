"""``stagrl zoo``: list the shipped checkpoints (``checkpoints/zoo.toml``); ``--check``
verifies their sha256."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from stagrl.zoo import DEFAULT_ZOO, check_zoo, load_zoo


def add_parser(sub: Any) -> None:
    zp = sub.add_parser(
        "zoo",
        help="list the shipped checkpoints (checkpoints/zoo.toml); --check verifies them",
        description="List every shipped checkpoint: name, the allocator that loads it, "
        "training recipe, seed, env-steps, the held-out TCR logged at its iteration, file. "
        "--check verifies each file's sha256 and that every .pt beside the zoo is listed "
        "(exit status 1 if not).",
    )
    zp.add_argument(
        "--zoo",
        type=Path,
        default=DEFAULT_ZOO,
        metavar="PATH",
        help=f"the zoo file (default {DEFAULT_ZOO})",
    )
    zp.add_argument("--check", action="store_true", help="verify the files' sha256")
    zp.add_argument(
        "--name", action="append", default=None, metavar="NAME",
        help="show this entry in full (repeatable)",
    )  # fmt: skip


def _cell(value: Any) -> str:
    return "" if value is None else f"{value:g}" if isinstance(value, float) else str(value)


def run(args: argparse.Namespace) -> int:
    if not args.zoo.is_file():
        raise ValueError(f"--zoo {args.zoo}: no such file")
    entries = load_zoo(args.zoo)
    if args.name:
        by_name = {e.name: e for e in entries}
        for name in args.name:
            if name not in by_name:
                raise ValueError(f"no zoo entry {name!r}; known: {', '.join(by_name)}")
        for name in args.name:
            e = by_name[name]
            for key, value in vars(e).items():
                if key == "metrics":
                    for m, v in value.items():
                        print(f"{'metrics.' + m:<24} {_cell(v)}")
                elif value is not None and key != "path":
                    print(f"{key:<24} {_cell(value)}")
            print()
    else:
        head = ("name", "policy", "recipe", "seed", "env-steps", "eval TCR", "file")
        rows = [
            (e.name, e.policy, e.recipe or "", str(e.seed), str(e.env_steps),
             _cell(e.metrics.get("eval_tcr")), e.file)
            for e in entries
        ]  # fmt: skip
        widths = [max(len(r[i]) for r in (head, *rows)) for i in range(len(head))]
        for r in (head, *rows):
            print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        total = sum(e.path.stat().st_size for e in entries if e.path.is_file())
        print(f"{len(entries)} models, {total / 1e6:.1f} MB (eval TCR: the held-out evaluation "
              "logged at the checkpoint's iteration; `--name NAME` for the rest)")  # fmt: skip
    if not args.check:
        return 0
    problems = check_zoo(entries, args.zoo.parent)
    for line in problems:
        print(f"FAIL {line}")
    if problems:
        print(f"zoo check: {len(problems)} problem(s)")
        return 1
    print(f"zoo check: all {len(entries)} files match their sha256; every .pt is listed")
    return 0

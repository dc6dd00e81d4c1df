"""``stagrl report``: docs/results.md generated from the reproduction's cells."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Any

from stagrl.experiments.report import DEFAULT_DATA, DEFAULT_PAGE


def add_parser(sub: Any) -> None:
    rp = sub.add_parser(
        "report",
        help="docs/results.md from the cells of `stagrl reproduce` (stored in docs/data/)",
        description="With --from DIR: store what the page needs of DIR/<table>/cells/*.json "
        "(and the commands in DIR/manifest.json) in --data, replacing the tables DIR has "
        "and keeping the others, and copy DIR's figures beside the page. Then, always: "
        "write the page from --data. --check writes nothing and exits 1 when the page "
        "is not what --data gives.",
    )
    rp.add_argument(
        "--from",
        dest="results",
        type=Path,
        default=None,
        metavar="DIR",
        help="a `stagrl reproduce --out` folder to store the cells of (default: none, "
        "the page from the stored cells only)",
    )
    rp.add_argument(
        "--data",
        type=Path,
        default=DEFAULT_DATA,
        metavar="PATH",
        help=f"the stored cells (default {DEFAULT_DATA})",
    )
    rp.add_argument(
        "--page",
        type=Path,
        default=DEFAULT_PAGE,
        metavar="PATH",
        help=f"the page to write (default {DEFAULT_PAGE}); its folder's studies/ and "
        "figures/ are read",
    )
    rp.add_argument("--check", action="store_true", help="compare only (exit 1 if stale)")


def run(args: argparse.Namespace) -> int:
    from stagrl.experiments.report import collect, load_data, merge, write_data
    from stagrl.experiments.report_page import FIGURES, render

    if args.check and args.results is not None:
        raise ValueError("--check compares the page with --data; it takes no --from")
    docs = args.page.parent
    if args.results is not None:
        new = collect(args.results)
        old = load_data(args.data) if args.data.is_file() else {}
        write_data(merge(old, new), args.data)
        print(f"wrote {args.data} ({len(new['cells'])} cells of {', '.join(new['tables'])})")
        for name in FIGURES:
            if (args.results / name).is_file():
                (docs / "figures").mkdir(parents=True, exist_ok=True)
                shutil.copy(args.results / name, docs / "figures" / name)
    if not args.data.is_file():
        raise ValueError(f"--data {args.data}: no such file (make it with --from DIR)")
    text = render(load_data(args.data), docs / "studies", docs / "figures")
    if args.check:
        current = args.page.read_text("utf-8") if args.page.is_file() else None
        if current != text:
            print(f"{args.page} is not current: run `stagrl report --data {args.data}`")
            return 1
        print(f"{args.page} is current ({len(text.splitlines())} lines)")
        return 0
    args.page.parent.mkdir(parents=True, exist_ok=True)
    args.page.write_text(text, "utf-8")
    print(f"wrote {args.page} ({len(text.splitlines())} lines)")
    return 0

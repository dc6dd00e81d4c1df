"""``stagrl report``: docs/results.md generated from the reproduction's cells, and
docs/performance.md from the benchmark records."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Any

from stagrl.reports.bench_record import DEFAULT_BENCH_DATA
from stagrl.reports.performance_page import DEFAULT_PERFORMANCE_PAGE, DEFAULT_TARGETS
from stagrl.reports.report import DEFAULT_DATA, DEFAULT_PAGE
from stagrl.utils import atomic_write


def add_parser(sub: Any) -> None:
    rp = sub.add_parser(
        "report",
        help="docs/results.md from the cells of `stagrl reproduce` (stored in docs/data/)",
        description="With --from DIR: store what the page needs of DIR/<table>/cells/*.json "
        "(and the commands in DIR/manifest.json) in --data, replacing the tables DIR has "
        "and keeping the others, and copy DIR's figures beside the page. Then, always: "
        "write the page from --data, and docs/performance.md from --bench-data and "
        "--targets. --check writes nothing and exits 1 when a page "
        "is not what its data give.",
    )
    rp.add_argument(
        "--from",
        dest="results",
        type=Path,
        action="append",
        default=None,
        metavar="DIR",
        help="a `stagrl reproduce --out` folder to store the cells of (repeatable: a table "
        "in several folders gets all their cells and commands; default: none, the page "
        "from the stored cells only)",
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
    rp.add_argument(
        "--bench-data",
        type=Path,
        default=None,
        metavar="PATH",
        help="the benchmark records of `stagrl bench ... --record` (default: bench.jsonl "
        f"beside --data, {DEFAULT_BENCH_DATA})",
    )
    rp.add_argument(
        "--targets",
        type=Path,
        default=None,
        metavar="PATH",
        help="the performance targets (default: performance.toml beside --data, "
        f"{DEFAULT_TARGETS}); when it exists, --performance-page is written too",
    )
    rp.add_argument(
        "--performance-page",
        type=Path,
        default=None,
        metavar="PATH",
        help="the performance page (default: performance.md beside --page, "
        f"{DEFAULT_PERFORMANCE_PAGE})",
    )
    rp.add_argument("--check", action="store_true", help="compare only (exit 1 if stale)")


def run(args: argparse.Namespace) -> int:
    from stagrl.reports.report import collect, combine, load_data, merge, write_data
    from stagrl.reports.report_page import FIGURES, render

    if args.check and args.results is not None:
        raise ValueError("--check compares the page with --data; it takes no --from")
    docs = args.page.parent
    if args.results is not None:
        new = combine([collect(folder) for folder in args.results])
        old = load_data(args.data) if args.data.is_file() else {}
        write_data(merge(old, new), args.data)
        print(f"wrote {args.data} ({len(new['cells'])} cells of {', '.join(new['tables'])})")
        for folder in args.results:
            for name in FIGURES:
                if (folder / name).is_file():
                    (docs / "figures").mkdir(parents=True, exist_ok=True)
                    shutil.copy(folder / name, docs / "figures" / name)
    if not args.data.is_file():
        raise ValueError(f"--data {args.data}: no such file (make it with --from DIR)")
    pages = [(args.page, render(load_data(args.data), docs / "studies", docs / "figures"))]
    targets = args.targets or args.data.parent / DEFAULT_TARGETS.name
    if targets.is_file():
        from stagrl.reports.performance_page import render_files

        bench_data = args.bench_data or args.data.parent / DEFAULT_BENCH_DATA.name
        perf_page = args.performance_page or docs / DEFAULT_PERFORMANCE_PAGE.name
        pages.append((perf_page, render_files(bench_data, targets)))
    stale = 0
    for page, text in pages:
        if args.check:
            current = page.read_text("utf-8") if page.is_file() else None
            if current != text:
                print(f"{page} is not current: run `stagrl report`")
                stale = 1
            else:
                print(f"{page} is current ({len(text.splitlines())} lines)")
            continue
        atomic_write(page, lambda fh, text=text: fh.write(text))
        print(f"wrote {page} ({len(text.splitlines())} lines)")
    return stale

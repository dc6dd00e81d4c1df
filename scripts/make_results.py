"""Assemble docs/results.md's reproduced part from `stagrl reproduce all`'s output.

    stagrl reproduce all --offline-episodes 50 --out results
    python scripts/make_results.py results       # rewrites the block between the markers

The tables are copied verbatim (headings demoted one level), the figures are copied to
docs/figures/; nothing is typed by hand. ``--docs DIR`` writes DIR/results.md and
DIR/figures/ instead.
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from _common import DOCS, UsageError, parser, rewrite_block, run

BEGIN, END = "<!-- reproduce:begin -->", "<!-- reproduce:end -->"


def write(results: Path, docs: Path = DOCS) -> Path:
    """Rewrite the reproduced block of ``docs``/results.md from ``results``; its path."""
    path = docs / "results.md"
    if BEGIN not in path.read_text() or END not in path.read_text():
        raise UsageError(f"{path} has no {BEGIN} ... {END} block to rewrite")
    manifest = json.loads((results / "manifest.json").read_text())
    parts = [BEGIN, ""]
    for name in ("table2", "table3", "table4"):
        text = (results / f"{name}.md").read_text().strip().splitlines()
        parts += ["#" + line if line.startswith("#") else line for line in text] + [""]
    for name in ("fig1", "fig1-seeds", "fig2"):
        shutil.copy(results / f"{name}.png", docs / "figures" / f"{name}.png")
    parts += [
        "## Figure 1: training curves",
        "",
        "![Figure 1](figures/fig1.png)",
        "",
        "Held-out TCR during training (32 episodes every 5 iterations, from the first "
        "test seed, or from the first validation seed for `stagrl-complete`, whose runs "
        "were evaluated on those), mean over the training seeds and the band from the "
        "lowest to the highest; `hungarian-dl` on each set of 32 episodes:",
        "",
        "![Figure 1, seeds](figures/fig1-seeds.png)",
        "",
        "## Figure 2: attention over time",
        "",
        "![Figure 2](figures/fig2.png)",
        "",
        f"Manifest of the run: stagrl {manifest.get('stagrl_version', '?')}, "
        f"torch {manifest.get('torch_version', '?')} (`results/manifest.json`).",
        "",
        END,
    ]
    return rewrite_block(path, BEGIN, END, parts)


def main(argv: Sequence[str] | None = None) -> None:
    p = parser(__file__, __doc__)
    p.add_argument("results", type=Path, nargs="?", default=Path("results"))
    p.add_argument("--docs", type=Path, default=DOCS, help="the docs folder (default docs/)")
    args = p.parse_args(argv)
    print(f"wrote {write(args.results, args.docs)}")


if __name__ == "__main__":
    sys.exit(run(main))

"""Assemble docs/results.md's reproduced part from `stagrl reproduce all`'s output.

    stagrl reproduce all --offline-episodes 50 --out results
    python docs/make_results.py results       # rewrites the block between the markers

The tables are copied verbatim (headings demoted one level), the figures are copied to
docs/figures/; nothing is typed by hand.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

BEGIN, END = "<!-- reproduce:begin -->", "<!-- reproduce:end -->"


def main(results: Path) -> None:
    docs = Path(__file__).parent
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
    path = docs / "results.md"
    text = path.read_text()
    head, _, rest = text.partition(BEGIN)
    _, _, tail = rest.partition(END)
    path.write_text(head + "\n".join(parts) + tail)


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "results"))

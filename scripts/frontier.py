"""TCR against completed/arrived: a PNG of where each allocator sits on the trade
(docs/results.md).

    python scripts/frontier.py results/complete.json results/commit.json ... \\
        --out docs/figures/frontier.png

Reads the ``--json`` files of ``scripts/seed_table.py`` (one cell, the same test episodes in
every file) and draws one point per fixed rule (its 95 % CI over episodes as bars) and per
learned group (the mean over its training seeds, the 95 % CI over seeds as bars, each seed
as a small dot). TCR can be raised by deferring work and completed/arrived cannot, so a
point up and to the right of another is better on both; one up and to the left trades.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

from _common import UsageError, parser, run
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from stagrl.utils import atomic_write

X, Y = "completion_rate", "tcr"


def read(paths: list[Path], cell: str) -> tuple[dict, dict, tuple]:
    """The rules and the learned groups of ``cell`` over ``paths``, and their episodes."""
    rules: dict[str, dict] = {}
    groups: dict[str, dict] = {}
    episodes = None
    for path in paths:
        data = json.loads(path.read_text())
        if cell not in data:
            raise UsageError(f"{path} has no cell {cell!r} (has {', '.join(data)})")
        entry = data[cell]
        these = (entry["episodes"], entry["seed"])
        if episodes not in (None, these):
            raise UsageError(f"{path} is on episodes {these}, the others on {episodes}")
        episodes = these
        for name, r in entry.get("rules", {}).items():
            if name in rules and rules[name][Y]["mean"] != r[Y]["mean"]:
                raise UsageError(f"{name} differs between the files on one cell")
            rules[name] = r
        for label, g in entry.items():
            if isinstance(g, dict) and "seeds" in g:
                groups[label] = g
    return rules, groups, episodes


def draw(rules: dict, groups: dict, title: str, out: Path) -> None:
    fig = Figure(figsize=(7.5, 5.8), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, r in rules.items():
        ax.errorbar(r[X]["mean"], r[Y]["mean"], xerr=r[X]["ci95"], yerr=r[Y]["ci95"],
                    fmt="s", color="0.3", ms=5, capsize=2, lw=0.8)  # fmt: skip
        ax.annotate(name, (r[X]["mean"], r[Y]["mean"]), xytext=(5, 4),
                    textcoords="offset points", fontsize=7, color="0.25")  # fmt: skip
    for i, (label, g) in enumerate(groups.items()):
        color = f"C{i % 10}"
        a = g["across_seeds"]
        ax.errorbar(a[X]["mean"], a[Y]["mean"], xerr=a[X]["ci95"], yerr=a[Y]["ci95"],
                    fmt="o", color=color, ms=6, capsize=2, lw=1.0,
                    label=f"{label} ({len(g['seeds'])} seeds)")  # fmt: skip
        ax.scatter([s[X]["mean"] for s in g["seeds"]], [s[Y]["mean"] for s in g["seeds"]],
                   s=9, color=color, alpha=0.5, lw=0)  # fmt: skip
    ax.set_xlabel("completed / arrived (%)")
    ax.set_ylabel("TCR (%)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    # below the axes: the points spread over the whole plot
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda fh: fig.savefig(fh, format="png"), binary=True)


def main(argv: Sequence[str] | None = None) -> None:
    ap = parser(__file__, __doc__)
    ap.add_argument("json", type=Path, nargs="+", help="scripts/seed_table.py --json files")
    ap.add_argument("--cell", default="N=30,rate=0.6")
    ap.add_argument("--out", type=Path, default=Path("docs/figures/frontier.png"))
    args = ap.parse_args(argv)
    rules, groups, (episodes, seed) = read(args.json, args.cell)
    n, rate = (part.partition("=")[2] for part in args.cell.split(","))
    draw(rules, groups, f"N = {n}, λ = {rate}: {episodes} test episodes from seed {seed:,}",
         args.out)  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(run(main))

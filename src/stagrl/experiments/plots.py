"""Figures from training logs (``progress.csv`` written by ``stagrl train``).

``stagrl plot training RUN [RUN ...] --out FIG.png`` draws, against training wall time,
the smoothed training TCR (sampled actions) and the periodic held-out evaluation TCR
(argmax actions), with optional horizontal reference lines for allocators' TCR.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from stagrl.utils import atomic_write


def read_progress(run: str | Path) -> dict[str, np.ndarray]:
    """Columns of ``RUN/progress.csv`` (or a CSV path) as float arrays (NaN where empty)."""
    path = Path(run)
    if path.is_dir():
        path = path / "progress.csv"
    if not path.is_file():
        raise ValueError(f"no training log at {path}")
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"training log {path} has no rows")

    def num(text: str) -> float:
        try:
            return float(text)
        except ValueError:
            return math.nan

    return {key: np.array([num(r.get(key, "")) for r in rows]) for key in rows[0]}


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` points (shorter at the start)."""
    out = np.empty_like(x)
    for i in range(len(x)):
        out[i] = np.nanmean(x[max(0, i - window + 1) : i + 1])
    return out


def training_curve(
    runs: Sequence[str | Path],
    out: str | Path,
    labels: Sequence[str] | None = None,
    references: Mapping[str, float] | None = None,
    window: int = 10,
) -> Path:
    """Write a PNG of TCR against training wall time for each run."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    labels = list(labels) if labels else [Path(r).name for r in runs]
    if len(labels) != len(runs):
        raise ValueError(f"expected {len(runs)} labels, got {len(labels)}")
    fig = Figure(figsize=(7, 4.2), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for run, label, color in zip(runs, labels, ("C0", "C1", "C2", "C3", "C4"), strict=False):
        log = read_progress(run)
        minutes = log["wall_s"] / 60.0
        ax.plot(
            minutes,
            smooth(log["tcr"], window),
            color=color,
            alpha=0.6,
            label=f"{label}: training episodes (sampled, {window}-iter mean)",
        )
        ev = np.isfinite(log["eval/tcr"])
        ax.plot(
            minutes[ev],
            log["eval/tcr"][ev],
            "o-",
            color=color,
            ms=3,
            label=f"{label}: held-out evaluation (argmax)",
        )
    for (name, value), style in zip(
        (references or {}).items(), ("--", ":", "-.", "--"), strict=False
    ):
        ax.axhline(value, ls=style, color="0.35", lw=1)
        ax.annotate(
            name,
            (ax.get_xlim()[1], value),
            xytext=(-4, 3),
            textcoords="offset points",
            ha="right",
            fontsize=8,
            color="0.25",
        )
    ax.set_xlabel("training wall time (min)")
    ax.set_ylabel("TCR (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(out, lambda fh: fig.savefig(fh, format="png"), binary=True)

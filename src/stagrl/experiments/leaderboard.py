"""A leaderboard of one evaluation: allocators ranked by TCR, each with its paired
difference from a reference allocator on the same episodes.

Every allocator of :func:`stagrl.experiments.evaluate.evaluate` runs the episodes
``seed, seed + 1, ...`` (a planner capped by ``offline_episodes`` the first of them), so
the difference of a metric is taken per episode, over the episodes both ran, and reported
as its mean ± the 95 % Student-t CI: narrower than the two CIs side by side, because each
episode's own difficulty cancels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from stagrl.env.metrics import mean_ci

# (per-episode metric, column title)
LEADERBOARD_METRICS: tuple[tuple[str, str], ...] = (
    ("tcr", "TCR (%)"),
    ("completion_rate", "completed/arrived (%)"),
)


def paired_difference(
    a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray], metric: str
) -> tuple[float, float, int]:
    """Mean, CI half-width and count of ``a[metric] - b[metric]`` per episode, over the
    first episodes both ran (an episode where either is undefined, NaN, is left out)."""
    x = np.asarray(a[metric], dtype=np.float64)
    y = np.asarray(b[metric], dtype=np.float64)
    n = min(len(x), len(y))
    return mean_ci(x[:n] - y[:n])


def _pm(mean: float, half: float, sign: bool = False) -> str:
    if not np.isfinite(mean):
        return "—"
    text = f"{mean:+.1f}" if sign else f"{mean:.1f}"
    return text + (f" ± {half:.2f}" if np.isfinite(half) else "")


def format_leaderboard(
    results: Mapping[str, Mapping[str, Any]],
    reference: str,
    metrics: Sequence[tuple[str, str]] = LEADERBOARD_METRICS,
) -> str:
    """Markdown table: rank | allocator | per metric its mean ± CI and its paired
    difference from ``reference`` | episodes; ranked by the first metric's mean.
    ``results`` as :func:`stagrl.experiments.evaluate.evaluate` returns them."""
    if reference not in results:
        raise ValueError(f"--paired {reference!r} is not among the evaluated allocators")
    ref = results[reference]["per_episode"]
    first = metrics[0][0]
    order = sorted(results, key=lambda n: -results[n]["summary"][first]["mean"])
    header = ["rank", "allocator"]
    for _key, title in metrics:
        header += [title, f"Δ vs {reference}"]
    header.append("episodes")
    rows = [header]
    for rank, name in enumerate(order, 1):
        summary, per = results[name]["summary"], results[name]["per_episode"]
        row = [str(rank), name]
        for key, _title in metrics:
            row.append(_pm(summary[key]["mean"], summary[key]["ci95"]))
            if name == reference:
                row.append("(reference)")
            else:
                row.append(_pm(*paired_difference(per, ref, key)[:2], sign=True))
        row.append(str(results[name]["episodes"]))
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    out = [
        f"Leaderboard: mean ± 95% CI; Δ: paired difference from {reference} on the same "
        "episodes (mean ± 95% CI over the episodes both ran, where both define the metric)",
        "",
        line(header),
        "| " + " | ".join("-" * w for w in widths) + " |",
    ]
    return "\n".join(out + [line(r) for r in rows[1:]])


__all__ = ["LEADERBOARD_METRICS", "format_leaderboard", "paired_difference"]

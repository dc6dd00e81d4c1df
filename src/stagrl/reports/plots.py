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
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"training log {path} is not a CSV file: {exc}") from None
    if not rows:
        raise ValueError(f"training log {path} has no rows")

    def num(text: str | None) -> float:
        try:
            return float(text)  # type: ignore[arg-type]
        except (TypeError, ValueError):  # empty, missing (a short row) or not a number
            return math.nan

    # a long row's extra values come under the key None: not a column
    keys = [key for key in rows[0] if isinstance(key, str)]
    missing = [key for key in PROGRESS_KEYS if key not in keys]
    if missing:
        raise ValueError(f"training log {path} has no column {missing[0]!r}")
    return {key: np.array([num(r.get(key)) for r in rows]) for key in keys}


PROGRESS_KEYS = ("iteration", "env_steps")  # what every figure of a training log reads


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` points (shorter at the start)."""
    out = np.empty_like(x)
    for i in range(len(x)):
        out[i] = np.nanmean(x[max(0, i - window + 1) : i + 1])
    return out


X_AXES = ("wall", "env_steps", "both")


def training_curve(
    runs: Sequence[str | Path],
    out: str | Path,
    labels: Sequence[str] | None = None,
    references: Mapping[str, float] | None = None,
    window: int = 10,
    x: str = "wall",
) -> Path:
    """Write a PNG of TCR for each run against training wall time (``x="wall"``), env steps
    (``"env_steps"``) or both side by side (``"both"``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if x not in X_AXES:
        raise ValueError(f"x must be one of {X_AXES}, got {x!r}")
    labels = list(labels) if labels else [Path(r).name for r in runs]
    if len(labels) != len(runs):
        raise ValueError(f"expected {len(runs)} labels, got {len(labels)}")
    axes_x = ["wall", "env_steps"] if x == "both" else [x]
    fig = Figure(figsize=(7 * len(axes_x), 4.2), dpi=110)
    FigureCanvasAgg(fig)
    logs = [read_progress(run) for run in runs]
    for run, log in zip(runs, logs, strict=True):
        lacking = [k for k in ("wall_s", "tcr", "eval/tcr") if k not in log]
        if lacking:
            raise ValueError(f"training log of {run} has no column {lacking[0]!r}")
    for col, which in enumerate(axes_x):
        ax = fig.add_subplot(1, len(axes_x), col + 1)
        for log, label, color in zip(logs, labels, ("C0", "C1", "C2", "C3", "C4"), strict=False):
            xs = log["wall_s"] / 60.0 if which == "wall" else log["env_steps"] / 1e6
            ax.plot(
                xs,
                smooth(log["tcr"], window),
                color=color,
                alpha=0.6,
                label=f"{label}: training episodes (sampled, {window}-iter mean)",
            )
            ev = np.isfinite(log["eval/tcr"])
            ax.plot(
                xs[ev],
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
        ax.set_xlabel("training wall time (min)" if which == "wall" else "env steps (millions)")
        ax.set_ylabel("TCR (%)")
        ax.grid(alpha=0.3)
    # one legend under the panels: it never hides a curve
    handles, names = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=7, loc="lower center", ncol=2, frameon=False)
    fig.tight_layout(rect=(0, 0.06 + 0.035 * len(runs), 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(out, lambda fh: fig.savefig(fh, format="png"), binary=True)


def _save_png(fig, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(out, lambda fh: fig.savefig(fh, format="png"), binary=True)


def return_curves(
    logs: Mapping[str, str | Path],
    out: str | Path,
    horizon: int = 300,
    window: int = 10,
    missing: Mapping[str, str] | None = None,
    title: str = "",
) -> Path:
    """The paper's Figure 1: smoothed episodic training return per algorithm.

    ``logs`` maps a legend label to a ``progress.csv`` (columns ``env_steps`` and
    ``episode_return``); x is training episodes (``env_steps / horizon``). ``missing``
    (label -> reason) is written under the axes, so an absent log is visible in the PNG.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for (label, path), color in zip(logs.items(), ("C0", "C1", "C2", "C3"), strict=False):
        log = read_progress(path)
        for col in ("env_steps", "episode_return"):
            if col not in log:
                raise ValueError(f"training log {path} has no column {col!r}")
        episodes = log["env_steps"] / horizon
        ret = log["episode_return"]
        ax.plot(episodes, ret, color=color, alpha=0.2, lw=0.8)
        ax.plot(episodes, smooth(ret, window), color=color, label=label)
    if not logs:
        ax.text(
            0.5, 0.5, "no training logs found", ha="center", va="center", transform=ax.transAxes
        )
    notes = [f"{k}: {v}" for k, v in (missing or {}).items()]
    if notes:
        fig.text(0.01, 0.01, "\n".join(notes), fontsize=6, color="0.35", va="bottom")
    ax.set_xlabel("training episodes")
    ax.set_ylabel(f"episodic return ({window}-iteration moving average)")
    ax.set_title(title or "Figure 1: training curves, N = 30, λ = 0.6", fontsize=9)
    ax.grid(alpha=0.3)
    if logs:
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout(rect=(0, 0.04 * len(notes), 1, 1))
    return _save_png(fig, out)


def attention_figure(trace: Mapping[str, object], out: str | Path, title: str = "") -> Path:
    """The paper's Figure 2: one agent's attention to three tasks over a window.

    ``trace`` (from :func:`stagrl.experiments.sweep.figures.attention_trace`): ``step``
    [T], ``attention`` and ``distance`` [3, T] (NaN while a task is not observed),
    ``labels`` [3], ``expiry_steps`` / ``service_steps`` (label -> step or None),
    ``switches`` (list of ``(step, label)``: the agent commits to that task, ``label`` is
    ``"other"`` for a task outside the three), optionally ``observed`` [T] (tasks the agent
    observes: uniform attention 1/K is drawn) and ``measure`` (whole-episode statistics
    of :func:`~stagrl.experiments.sweep.figures.attention_measure`, written under the axes).

    The attention axis is scaled to the data (not to [0, 1]) so that small differences
    show; the events (expiry, service start) are in the legend, never as text that could
    overlap, and target changes are labelled in staggered rows.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    step = np.asarray(trace["step"])
    att, dist = np.asarray(trace["attention"]), np.asarray(trace["distance"])
    labels = list(trace["labels"])  # type: ignore[arg-type]
    colors = dict(zip(labels, ("C3", "C0", "C2"), strict=False))
    fig = Figure(figsize=(7.5, 6.0), dpi=110)
    FigureCanvasAgg(fig)
    top, bottom = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2, sharex=None)
    for row, label in enumerate(labels):
        top.plot(step, att[row], color=colors[label], label=label, lw=1.6)
        bottom.plot(step, dist[row], color=colors[label], lw=1.2)
    if trace.get("observed") is not None:
        k = np.asarray(trace["observed"], dtype=float)
        uniform = np.where(k > 0, 1.0 / np.maximum(k, 1.0), np.nan)
        top.plot(step, uniform, color="0.4", ls=(0, (1, 2)), lw=1.2, label="uniform 1/K")
    events = _attention_events(trace, colors)
    for ax in (top, bottom):
        for s, _text, color, style in events:
            ax.axvline(s, color=color, ls=style, lw=1.2)
        for s, _label in list(trace.get("switches", [])):  # type: ignore[arg-type]
            ax.axvline(s, color="0.2", ls="-", lw=0.6, alpha=0.6)
        ax.grid(alpha=0.3)
    lo, hi = np.nanmin(att), np.nanmax(att)
    if trace.get("observed") is not None and np.isfinite(uniform).any():
        lo, hi = min(lo, np.nanmin(uniform)), max(hi, np.nanmax(uniform))
    pad = max(0.02, 0.12 * (hi - lo))
    top.set_ylim(max(0.0, lo - pad), min(1.0, hi + 2.5 * pad))
    _attention_key(top, bottom, trace, events)
    top.set_ylabel("attention α (head mean)")
    bottom.set_ylabel("distance to agent (m)")
    bottom.set_xlabel("step")
    top.set_title(title or "Figure 2: attention of one agent to three tasks", fontsize=9)
    _attention_footer(fig, dict(trace.get("measure") or {}))  # type: ignore[call-overload]
    return _save_png(fig, out)


def _attention_events(trace: Mapping[str, object], colors: dict) -> list[tuple]:
    """Figure 2's events: ``(step, legend text, colour, line style)`` per expiry and service
    start of the three tasks."""
    events = []
    for key, what, style in (("expiry_steps", "expires", "--"), ("service_steps", "reached", ":")):
        for label, s in dict(trace.get(key, {})).items():  # type: ignore[arg-type]
            if s is not None:
                events.append((s, f"{label} {what} (step {s})", colors[label], style))
    return events


def _attention_key(top, bottom, trace: Mapping[str, object], events: list[tuple]) -> None:
    """Figure 2's target-change labels (staggered rows) and its legend."""
    from matplotlib.lines import Line2D

    for i, (s, label) in enumerate(list(trace.get("switches", []))):  # type: ignore[arg-type]
        top.annotate(
            f"→ {label}", (s, 0.97 - 0.08 * (i % 3)), xycoords=("data", "axes fraction"),
            fontsize=7, color="0.2", ha="left", va="top",
        )  # fmt: skip
    handles, names = top.get_legend_handles_labels()
    for _s, text, color, style in sorted(events):
        handles.append(Line2D([], [], color=color, ls=style, lw=1.2))
        names.append(text)
    if trace.get("switches"):
        handles.append(Line2D([], [], color="0.2", lw=0.6, alpha=0.6))
        names.append("agent commits to a task")
    # in the distance panel's lower part, which the curves leave empty (up close they end)
    bottom.legend(handles, names, fontsize=7, loc="lower left", ncol=2, framealpha=0.85)


def _attention_footer(fig, measure: dict) -> None:
    """Figure 2's whole-episode statistics under the axes (when given), then the layout."""
    if measure.get("agent_steps"):
        fig.text(
            0.01, 0.01,
            f"Whole episode, {measure['agent_steps']:,} agent-steps with ≥ 2 observed tasks: "
            f"the most-attended task is the most urgent one in "
            f"{measure['top_is_most_urgent']:.0f}%\nand the nearest one in "
            f"{measure['top_is_nearest']:.0f}% (uniform attention: "
            f"{measure['uniform']:.0f}%); mean spread max − min α = {measure['spread']:.3f} "
            f"(mean 1/K = {measure['mean_inverse_k']:.3f}).",
            fontsize=7, color="0.25", va="bottom",
        )  # fmt: skip
        fig.tight_layout(rect=(0, 0.06, 1, 1))
    else:
        fig.tight_layout()


_METRIC_NAMES = {"eval/tcr": "TCR", "eval/completion_rate": "completed/arrived"}


def seed_bands(
    groups: Mapping[str, Sequence[str | Path]],
    out: str | Path,
    references: Mapping[str, float] | None = None,
    metric: str = "eval/tcr",
) -> Path:
    """Held-out evaluation ``metric`` against env steps for groups of runs (one group =
    one recipe's training seeds): the mean over the seeds with the band between the lowest
    and the highest seed, and each seed as a thin line. Iterations where not every seed of
    a group has a value are left out of its mean and band."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 4.4), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if len(groups) > 10:
        raise ValueError(f"at most 10 groups (one colour each), got {len(groups)}")
    for (label, runs), color in zip(groups.items(), [f"C{i}" for i in range(10)], strict=False):
        logs = [read_progress(r) for r in runs]
        if any(metric not in log for log in logs):
            raise ValueError(f"{label}: a run's progress.csv has no column {metric!r}")
        series = []
        for log in logs:
            ok = np.isfinite(log[metric])
            series.append(dict(zip(log["env_steps"][ok], log[metric][ok], strict=True)))
            ax.plot(log["env_steps"][ok] / 1e6, log[metric][ok], color=color, lw=0.7, alpha=0.35)
        bc = [log["env_steps"][np.isfinite(log["bc/agreement"])] for log in logs
              if "bc/agreement" in log]  # fmt: skip
        last_bc = max((float(b.max()) for b in bc if b.size), default=0.0)
        if last_bc:  # the imitation phase (iterations with a bc/ value)
            ax.axvspan(0, last_bc / 1e6, color=color, alpha=0.07, lw=0,
                       label=f"{label}: imitation phase")  # fmt: skip
        shared = sorted(set.intersection(*(set(s) for s in series)))
        if shared:
            ys = np.array([[s[x] for x in shared] for s in series])  # [seeds, points]
            xs = np.array(shared) / 1e6
            ax.fill_between(xs, ys.min(0), ys.max(0), color=color, alpha=0.18, lw=0)
            name = (f"{label}: mean of {len(runs)} seeds (band: lowest to highest)"
                    if len(runs) > 1 else f"{label}: 1 seed")  # fmt: skip
            ax.plot(xs, ys.mean(0), "o-", color=color, ms=3, label=name)
    styles = ("--", ":", "-.", "--")
    for (name, value), style in zip((references or {}).items(), styles, strict=False):
        ax.axhline(value, ls=style, color="0.35", lw=1, label=f"{name} ({value:.1f})")
    ax.set_xlabel("env steps (millions)")
    measure = _METRIC_NAMES.get(metric, metric.split("/")[-1])
    ax.set_ylabel(f"held-out {measure} (%)")
    ax.set_title("argmax actions", fontsize=8, loc="right")
    ax.grid(alpha=0.3)
    handles, names = ax.get_legend_handles_labels()
    ncol = 2 if max(map(len, names), default=0) <= 48 else 1  # long labels: one column
    fig.legend(handles, names, fontsize=7, loc="lower center", ncol=ncol, frameon=False)
    rows = math.ceil(len(names) / ncol)
    height = 3.4 + 0.15 * rows  # inches: the axes keep their height, the legend grows
    fig.set_size_inches(7.5, height)
    fig.tight_layout(rect=(0, (0.15 + 0.15 * rows) / height, 1, 1))
    return _save_png(fig, out)

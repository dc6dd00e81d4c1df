"""TCR / ART / ACR accumulators (exact definitions in docs/scenario.md).

Per episode:

- **TCR** = completed / (completed + expired), in %. Tasks still open at the horizon
  (arrived, neither completed nor expired) are reported as ``open``, not counted.
- **ART** = mean over completed tasks of (service start - arrival), in s. ``latency`` is the
  mean of (completion - arrival).
- **completion_rate** = completed / arrived, in %: deferring work cannot raise it.
- **on_time_rate** = of the arrived tasks whose deadline has passed (all of them resolved:
  started in time or expired), the % started in time. Neither counts open tasks as lost or
  won by choice of horizon the way TCR's exclusion does.
- **ACR** = of agent-steps in which an agent is travelling to a target task, the % whose
  target is shared with another agent. ``conflict_steps`` = % of steps with any conflict.

Aggregation over episodes (:func:`summarize`) is the mean with a 95% Student-t CI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

METRICS = (
    "tcr",
    "art",
    "acr",
    "latency",
    "conflict_steps",
    "completed",
    "expired",
    "open",
    "arrived",
    "completion_rate",
    "on_time_rate",
    "return",
)


@dataclass
class MetricAccumulator:
    """Running per-env sums over one batch of episodes."""

    num_envs: int
    sums: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in (
            "completed",
            "expired",
            "response",
            "latency",
            "targeting",
            "shared",
            "conflict_steps",
            "steps",
            "dropped",
            "return",
        ):
            self.sums[key] = torch.zeros(self.num_envs, dtype=torch.float64)

    def add(self, key: str, value: torch.Tensor) -> None:
        self.sums[key].add_(value)  # in float64, the sums' dtype

    def episode(
        self,
        open_tasks: torch.Tensor,
        arrived: torch.Tensor,
        due: torch.Tensor | None = None,
        due_started: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Per-env episode metrics ``[E]`` (float64; NaN where undefined). ``due`` = arrived
        tasks whose deadline has passed, ``due_started`` = those of them that were started
        in time (``on_time_rate``; NaN without them)."""
        s = self.sums
        nan = torch.full_like(s["completed"], math.nan)
        resolved = s["completed"] + s["expired"]
        return {
            "tcr": torch.where(resolved > 0, 100.0 * s["completed"] / resolved, nan),
            "art": torch.where(s["completed"] > 0, s["response"] / s["completed"], nan),
            "latency": torch.where(s["completed"] > 0, s["latency"] / s["completed"], nan),
            "acr": torch.where(
                s["targeting"] > 0, 100.0 * s["shared"] / s["targeting"], torch.zeros_like(nan)
            ),
            "conflict_steps": 100.0 * s["conflict_steps"] / s["steps"].clamp_min(1),
            "completed": s["completed"].clone(),
            "expired": s["expired"].clone(),
            "open": open_tasks.to(torch.float64),
            "arrived": arrived.to(torch.float64),
            "completion_rate": torch.where(
                arrived > 0, 100.0 * s["completed"] / arrived.to(torch.float64), nan
            ),
            "on_time_rate": nan.clone()
            if due is None
            else torch.where(due > 0, 100.0 * due_started.to(torch.float64) / due, nan),
            "dropped_obs": s["dropped"].clone(),
            "return": s["return"].clone(),
        }


UNDEFINED = -1.0  # flat infos: a metric with no defined value yet (every metric is >= 0)


def flat_episode_info(metrics: dict[str, torch.Tensor], env: int = 0) -> dict[str, float]:
    """``{"episode_<metric>": float}`` of env ``env``: flat, NaN-free scalars for external
    libraries (PettingZoo, TorchRL), with :data:`UNDEFINED` where a metric is undefined
    (e.g. TCR before any task completed or expired), so equal episodes give equal infos."""
    out = {}
    for key, value in metrics.items():
        x = float(value[env])
        out[f"episode_{key}"] = UNDEFINED if math.isnan(x) else x
    return out


def mean_ci(values: np.ndarray, level: float = 0.95) -> tuple[float, float, int]:
    """Mean, half-width of the Student-t CI, and count of the finite values."""
    from scipy import stats

    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return math.nan, math.nan, 0
    if n == 1:
        return float(x[0]), math.nan, 1
    half = stats.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / math.sqrt(n)
    return float(x.mean()), float(half), n


def summarize(per_episode: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """``{metric: {"mean", "ci95", "n"}}`` from per-episode arrays."""
    out = {}
    for key, values in per_episode.items():
        mean, half, n = mean_ci(values)
        out[key] = {"mean": mean, "ci95": half, "n": n}
    return out

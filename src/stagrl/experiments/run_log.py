"""A run's log: ``progress.csv`` (one row per iteration, :data:`COLUMNS`; appended on
resume), TensorBoard when installed, and the one-line progress of ``progress='lines'``."""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path
from typing import Any

import torch

from stagrl.utils import atomic_write

COLUMNS = (
    "iteration",
    "env_steps",
    "wall_s",
    "episode_return",
    "tcr",
    "art",
    "acr",
    "completion_rate",
    "loss/policy",
    "loss/value",
    "loss/entropy",
    "loss/grad_penalty",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "explained_variance",
    "grad_norm/actor",
    "grad_norm/critic",
    "decision_fraction",
    "time/rollout_s",
    "time/update_s",
    "time/eval_s",
    "eval/tcr",
    "eval/art",
    "eval/acr",
    "eval/return",
    "eval/completion_rate",
    "loss/bc",
    "bc/agreement",
    "bc/teacher_fraction",
)
PROGRESS = "progress.csv"


class RunLog:
    """``progress.csv`` (appended on resume, rows past the checkpoint dropped) and
    TensorBoard when it is installed."""

    def __init__(
        self, out: Path, csv_path: Path, iteration: int, env_steps: int, resume: bool
    ) -> None:
        rows: list[dict[str, str]] = []
        if resume and csv_path.exists():
            with csv_path.open(newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if int(r["iteration"]) <= iteration]

        def write(fh) -> None:
            writer = csv.DictWriter(fh, COLUMNS, extrasaction="ignore", restval="")
            writer.writeheader()
            writer.writerows(rows)

        atomic_write(csv_path, write)  # a temp named with our pid (outputs.remove_stale_temps)
        self.last_eval = next((r["eval/tcr"] for r in reversed(rows) if r.get("eval/tcr")), "-")
        self._fh = csv_path.open("a", newline="")
        self._csv = csv.DictWriter(self._fh, COLUMNS, extrasaction="ignore", restval="")
        self._tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            print(
                "stagrl: tensorboard is not installed; logging to progress.csv only",
                file=sys.stderr,
            )
        else:
            # x-axis: env steps, so runs with different --num-envs line up
            self._tb = SummaryWriter(str(out / "tb"), purge_step=env_steps + 1)

    def write(self, row: dict[str, Any]) -> None:
        self._csv.writerow({k: _fmt(v) for k, v in row.items()})
        self._fh.flush()
        if "eval/tcr" in row:
            self.last_eval = f"{row['eval/tcr']:.1f}"
        if self._tb is not None:
            for key, value in row.items():
                if key != "env_steps" and isinstance(value, int | float) and math.isfinite(value):
                    self._tb.add_scalar(key, value, row["env_steps"])

    def close(self, configs: dict[str, Any], last: dict[str, Any]) -> None:
        """Close the CSV; TensorBoard gets the run's hyper-parameters beside its last metrics."""
        self._fh.close()
        if self._tb is not None:
            if last:
                hparams = {
                    f"{group}/{k}": v
                    for group in ("ppo", "maddpg", "actor_config", "critic_config", "scenario")
                    for k, v in configs.get(group, {}).items()
                    if isinstance(v, int | float | str | bool)
                }
                hparams["seed"] = configs["seed"]
                metrics = {
                    f"hparam/{k}": v
                    for k, v in last.items()
                    if k in ("tcr", "eval/tcr", "eval/acr", "episode_return")
                    and isinstance(v, int | float) and math.isfinite(v)
                }  # fmt: skip
                self._tb.add_hparams(hparams, metrics, run_name=".", global_step=last["env_steps"])
            self._tb.close()


def print_progress(
    algo: str, row: dict[str, Any], last_eval: str, iterations: int | None,
    minutes: float | None, file: Any = None,
) -> None:  # fmt: skip
    """One line per iteration (when stderr is not a terminal): iteration, env steps, wall
    time, the budget's ETA, train and last held-out TCR."""
    done = row["iteration"] / iterations if iterations else None
    if minutes:
        done = max(done or 0.0, row["wall_s"] / (60.0 * minutes))
    eta = f"{max(0.0, row['wall_s'] * (1 - done) / done / 60):.1f} min" if done else "?"
    print(
        f"{algo}: iteration {row['iteration']}, {row['env_steps']:,} env-steps, "
        f"{row['wall_s'] / 60:.1f} min, ETA {eta}; train TCR {row.get('tcr', math.nan):.1f}%, "
        f"eval TCR {last_eval}",
        file=file, flush=True,
    )  # fmt: skip


def _episode_means(episode: dict[str, torch.Tensor]) -> dict[str, float]:
    """Training-episode means for the CSV (``episode_return``: the team return)."""
    keys = {"episode_return": "return", "tcr": "tcr", "art": "art", "acr": "acr"}
    keys["completion_rate"] = "completion_rate"
    return {k: _nanmean(episode[m]) for k, m in keys.items()}


def _nanmean(x: torch.Tensor) -> float:
    x = x.double()
    x = x[torch.isfinite(x)]
    return float(x.mean()) if x.numel() else math.nan


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value

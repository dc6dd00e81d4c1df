"""The settings every trainer's run shares (:class:`RunConfig`: budget, seeds, evaluation,
model selection, checkpoint cadence, generalist ranges), the training episodes' seeds and
the validation a ``keep_best`` checkpoint was selected on."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from stagrl.experiments.evaluate import EVAL_SEED, TEST_EPISODES, VALID_SEED
from stagrl.utils import ConfigBase, doc_field, is_int, is_num

BEST = "best.pt"  # RunConfig.keep_best
SELECT_ON = ("tcr", "completion_rate")  # RunConfig.select_on: evaluation metrics, higher wins


@dataclass(frozen=True)
class RunConfig(ConfigBase):
    """The run settings every trainer shares (the algorithm's own config is separate)."""

    minutes: float | None = doc_field("wall-clock budget over the run (minutes)", default=None)
    iterations: int | None = doc_field("iteration budget over the whole run", default=None)
    seed: int = doc_field("training seed (models, sampling, episode seeds)", default=0)
    resume: bool = doc_field("continue the run in the output folder", default=False)
    progress: bool | str = doc_field(
        "True: a progress bar; 'lines': one line per iteration on stderr; False: quiet",
        default=True,
    )
    eval_every: int = doc_field("held-out evaluation every K iterations (0: never)", default=10)
    eval_episodes: int = doc_field("held-out episodes per evaluation", default=16)
    eval_seed: int = doc_field(
        "first episode seed of the evaluations (default: the first test episodes, as the "
        f"tables'; {VALID_SEED:,}: a validation range no table uses)",
        default=EVAL_SEED,
    )
    keep_best: bool = doc_field(
        f"also write {BEST}: the checkpoint of the evaluation with the highest select_on "
        "(model selection; needs a validation eval_seed, not the test episodes)",
        default=False,
    )
    select_on: str = doc_field(
        f"the evaluation metric keep_best maximises: one of {', '.join(SELECT_ON)} "
        "(completion_rate: completed/arrived, which deferring work cannot raise)",
        default="tcr",
    )
    eval_cells: tuple[tuple[int, float], ...] | None = doc_field(
        "evaluate on each (N, lambda) cell, eval_episodes each, and log (and select on) the "
        "mean over the cells (ours: validation of a generalist); default: the run's scenario",
        default=None,
    )
    checkpoint_every_s: float = doc_field("seconds between checkpoints on disk", default=300.0)
    agents_range: tuple[int, int] | None = doc_field(
        "generalist training (ours): each iteration draws N uniformly from [lo, hi]", default=None
    )
    rate_range: tuple[float, float] | None = doc_field(
        "generalist training (ours): each iteration draws lambda uniformly from [lo, hi]",
        default=None,
    )
    loggers: tuple[str, ...] | None = doc_field(
        "where metrics go beside progress.csv: any of tensorboard, wandb, mlflow (each must "
        "be installed); default: tensorboard when installed",
        default=None,
    )

    def __post_init__(self) -> None:
        _check_budget(self.minutes, self.iterations, self.seed, self.eval_every,
                      self.eval_episodes, self.checkpoint_every_s)  # fmt: skip
        self.need_bools("resume", "keep_best")
        if self.loggers is not None:
            from stagrl.experiments.run_log import check_loggers

            object.__setattr__(self, "loggers", tuple(self.loggers))  # a list from TOML
            check_loggers(self.loggers, required=False)  # names here; packages at start
        self.need(
            self.select_on in SELECT_ON,
            f"select_on must be one of {', '.join(SELECT_ON)}, got {self.select_on!r}",
        )
        self.need(
            is_int(self.eval_seed) and self.eval_seed >= EVAL_SEED,
            f"eval_seed must be an integer >= {EVAL_SEED:,} (training uses the seeds below), "
            f"got {self.eval_seed!r}",
        )
        if self.keep_best:
            self.need(self.eval_every > 0, "keep_best needs evaluations (eval_every > 0)")
            self.need(
                not EVAL_SEED <= self.eval_seed < EVAL_SEED + TEST_EPISODES,
                f"keep_best selects on the evaluation episodes: give a validation eval_seed "
                f"outside the test episodes [{EVAL_SEED:,}, {EVAL_SEED + TEST_EPISODES:,}) "
                f"(e.g. {VALID_SEED:,})",
            )
        for name, kind in (("agents_range", int), ("rate_range", float)):
            value = getattr(self, name)
            if value is None:
                continue
            ok = len(value) == 2 and all(is_num(v) for v in value) and 0 < value[0] <= value[1]
            if kind is int:
                ok = ok and all(float(v).is_integer() for v in value)
            self.need(ok, f"{name} must be two numbers 0 < lo <= hi, got {value!r}")
        if self.eval_cells is not None:
            cells = self.eval_cells
            ok = isinstance(cells, tuple | list) and len(cells) > 0
            for cell in cells if ok else ():
                ok = ok and isinstance(cell, tuple | list) and len(cell) == 2
                ok = ok and all(is_num(v) for v in cell) and cell[0] >= 1 and cell[1] > 0
                ok = ok and float(cell[0]).is_integer()
            self.need(ok, f"eval_cells must be (N >= 1, lambda > 0) pairs, got {cells!r}")
        self.need(
            self.progress in (True, False, "lines"),
            f"progress must be True, False or 'lines', got {self.progress!r}",
        )


def _check_budget(minutes, iterations, seed, eval_every, eval_episodes, checkpoint_every_s):
    if minutes is not None and not (
        isinstance(minutes, int | float)
        and not isinstance(minutes, bool)
        and math.isfinite(minutes)
        and minutes > 0
    ):
        raise ValueError(f"minutes must be a number > 0, got {minutes!r}")
    if iterations is not None and not (is_int(iterations) and iterations > 0):
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    if not (is_int(seed) and seed >= 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not (is_int(eval_every) and eval_every >= 0):
        raise ValueError(f"eval_every must be an integer >= 0, got {eval_every!r}")
    if not (is_int(eval_episodes) and eval_episodes > 0):
        raise ValueError(f"eval_episodes must be a positive integer, got {eval_episodes!r}")
    if not (isinstance(checkpoint_every_s, int | float) and checkpoint_every_s >= 0):
        raise ValueError(f"checkpoint_every_s must be >= 0, got {checkpoint_every_s!r}")


def train_seeds(seed: int, iteration: int, num_envs: int) -> list[int]:
    """Episode seeds of the ``iteration``-th iteration (0-based): all below ``EVAL_SEED``."""
    return [(seed * 10_000 + iteration * num_envs + e) % EVAL_SEED for e in range(num_envs)]


# what a keep_best entry was chosen on (RunConfig fields; see selection)
SELECTION_KEYS = ("eval_seed", "eval_episodes", "eval_cells", "select_on")


def selection(rc: RunConfig) -> dict[str, Any]:
    """The validation a ``keep_best`` entry is selected on (``eval_cells`` only when given,
    ``select_on`` only when not TCR, so entries written before it existed still match)."""
    chosen: dict[str, Any] = {"eval_seed": rc.eval_seed, "eval_episodes": rc.eval_episodes}
    if rc.eval_cells:
        chosen["eval_cells"] = [[int(n), float(r)] for n, r in rc.eval_cells]
    if rc.select_on != "tcr":
        chosen["select_on"] = rc.select_on
    return chosen


def check_selection(best: dict[str, Any], rc: RunConfig) -> None:
    """Raises ValueError unless ``rc`` evaluates as the run's saved ``best`` was selected
    (the same eval_seed, eval_episodes, cells and select_on): a best value on other
    episodes, cells or metrics does not compare."""
    now, unset = selection(rc), {"select_on": "tcr"}  # what a missing entry means
    for key in SELECTION_KEYS:
        value, saved = now.get(key, unset.get(key)), best.get(key, unset.get(key))
        if saved != value:
            raise ValueError(
                f"--resume --keep-best: the run's best checkpoint was selected with {key} "
                f"{saved!r}, not {value!r}; resume with the run's evaluation settings"
            )

"""A run's log: ``progress.csv`` (one row per iteration, :data:`COLUMNS`; appended on
resume, always written: it is the run's record), the loggers a run asks for
(:data:`LOGGERS`: TensorBoard, Weights & Biases, MLflow; one interface, :class:`Logger`),
and the one-line progress of ``progress='lines'``.

Every logger gets the run's hyper-parameters when the run starts (:func:`hparams`: the
scenario, algorithm, actor and critic configs and the seed), each iteration's scalars
against env steps (so runs with different ``--num-envs`` line up), and the last metrics
when it ends."""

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
# the loggers a run can use beside progress.csv, and the package each needs
LOGGERS = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
DEFAULT_LOGGERS = ("tensorboard",)  # used when installed; a note otherwise
HPARAM_GROUPS = ("ppo", "maddpg", "actor_config", "critic_config", "scenario")
FINAL_METRICS = ("tcr", "eval/tcr", "eval/acr", "eval/completion_rate", "episode_return")


def check_loggers(names: tuple[str, ...] | list[str], required: bool = True) -> list[str]:
    """``names`` if each is one of :data:`LOGGERS` and, when ``required``, installed
    (one-line ``ValueError`` otherwise)."""
    import importlib.util

    out = []
    for name in names:
        if name not in LOGGERS:
            raise ValueError(f"unknown logger {name!r}; known: {', '.join(LOGGERS)}")
        if importlib.util.find_spec(LOGGERS[name]) is None:
            if required:
                raise ValueError(f"logger {name!r} needs {LOGGERS[name]}: pip install {name}")
            continue
        out.append(name)
    return out


def hparams(configs: dict[str, Any]) -> dict[str, Any]:
    """The run's hyper-parameters, flat (``group/key``), scalars only, and the seed."""
    out: dict[str, Any] = {
        f"{group}/{k}": v
        for group in HPARAM_GROUPS
        for k, v in configs.get(group, {}).items()
        if isinstance(v, int | float | str | bool)
    }
    out["seed"] = configs.get("seed")
    out["algo"] = configs.get("algo")
    return out


def _scalars(row: dict[str, Any]) -> dict[str, float]:
    return {
        k: float(v)
        for k, v in row.items()
        if k != "env_steps" and isinstance(v, int | float) and math.isfinite(v)
    }


class Logger:
    """One destination of a run's metrics: :meth:`start` (hyper-parameters), :meth:`log`
    (an iteration's scalars at ``step`` env steps), :meth:`close` (the last metrics)."""

    def start(self, params: dict[str, Any]) -> None:
        pass

    def log(self, scalars: dict[str, float], step: int) -> None:
        raise NotImplementedError

    def close(self, params: dict[str, Any], last: dict[str, float], step: int) -> None:
        pass


class TensorBoardLogger(Logger):
    """``OUT/tb``: scalars by env steps; the hyper-parameters as text at the start and as
    TensorBoard's HPARAMS entry beside the last metrics at the end."""

    def __init__(self, out: Path, env_steps: int) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(out / "tb"), purge_step=env_steps + 1)

    def start(self, params: dict[str, Any]) -> None:
        lines = [f"| {k} | {v} |" for k, v in params.items()]
        self.tb.add_text("hparams", "\n".join(["| key | value |", "| --- | --- |", *lines]))

    def log(self, scalars: dict[str, float], step: int) -> None:
        for key, value in scalars.items():
            self.tb.add_scalar(key, value, step)

    def close(self, params: dict[str, Any], last: dict[str, float], step: int) -> None:
        if last:
            metrics = {f"hparam/{k}": v for k, v in last.items() if k in FINAL_METRICS}
            clean = {k: v for k, v in params.items() if v is not None}
            self.tb.add_hparams(clean, metrics, run_name=".", global_step=step)
        self.tb.close()


class WandbLogger(Logger):
    """A Weights & Biases run in ``OUT`` (offline unless ``WANDB_MODE`` says otherwise:
    nothing leaves the machine by default), named after the run folder."""

    def __init__(self, out: Path, resume: bool) -> None:
        import os

        import wandb

        self.wandb = wandb
        mode = os.environ.get("WANDB_MODE", "offline")
        self.run = wandb.init(
            dir=str(out), name=out.name, mode=mode, resume="allow" if resume else None
        )

    def start(self, params: dict[str, Any]) -> None:
        self.run.config.update(params, allow_val_change=True)

    def log(self, scalars: dict[str, float], step: int) -> None:
        self.run.log({**scalars, "env_steps": step})

    def close(self, params: dict[str, Any], last: dict[str, float], step: int) -> None:
        for k in FINAL_METRICS:
            if k in last:
                self.run.summary[k] = last[k]
        self.run.finish()


class MLflowLogger(Logger):
    """An MLflow run (tracking URI from ``MLFLOW_TRACKING_URI``, else ``OUT/mlruns``)."""

    def __init__(self, out: Path) -> None:
        import os

        import mlflow

        self.mlflow = mlflow
        if not os.environ.get("MLFLOW_TRACKING_URI"):
            mlflow.set_tracking_uri((out / "mlruns").resolve().as_uri())
        mlflow.start_run(run_name=out.name)

    def start(self, params: dict[str, Any]) -> None:
        self.mlflow.log_params({k: v for k, v in params.items() if v is not None})

    def log(self, scalars: dict[str, float], step: int) -> None:
        clean = {k.replace("/", "."): v for k, v in scalars.items()}
        self.mlflow.log_metrics(clean, step=step)

    def close(self, params: dict[str, Any], last: dict[str, float], step: int) -> None:
        self.mlflow.end_run()


def make_loggers(names: list[str], out: Path, env_steps: int, resume: bool) -> list[Logger]:
    """The :class:`Logger` of each of ``names`` (checked by :func:`check_loggers`)."""
    made: list[Logger] = []
    for name in names:
        if name == "tensorboard":
            made.append(TensorBoardLogger(out, env_steps))
        elif name == "wandb":
            made.append(WandbLogger(out, resume))
        elif name == "mlflow":
            made.append(MLflowLogger(out))
    return made


class RunLog:
    """``progress.csv`` (appended on resume, rows past the checkpoint dropped) and the
    run's loggers (``loggers``: names of :data:`LOGGERS`; by default TensorBoard when it is
    installed, with a note when it is not)."""

    def __init__(
        self,
        out: Path,
        csv_path: Path,
        iteration: int,
        env_steps: int,
        resume: bool,
        loggers: tuple[str, ...] | list[str] | None = None,
    ) -> None:
        rows: list[dict[str, str]] = []
        if resume and csv_path.exists():
            with csv_path.open(newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if int(r["iteration"]) <= iteration]

        def write(fh) -> None:
            writer = csv.DictWriter(fh, COLUMNS, extrasaction="ignore", restval="")
            writer.writeheader()
            writer.writerows(rows)

        if loggers is None:
            names = check_loggers(DEFAULT_LOGGERS, required=False)
            if not names:
                print(
                    "stagrl: tensorboard is not installed; logging to progress.csv only",
                    file=sys.stderr,
                )
        else:
            names = check_loggers(list(loggers))
        atomic_write(csv_path, write)  # a temp named with our pid (outputs.remove_stale_temps)
        self.last_eval = next((r["eval/tcr"] for r in reversed(rows) if r.get("eval/tcr")), "-")
        self._fh = csv_path.open("a", newline="")
        self._csv = csv.DictWriter(self._fh, COLUMNS, extrasaction="ignore", restval="")
        self.loggers = make_loggers(names, out, env_steps, resume)
        self._params: dict[str, Any] = {}

    def start(self, configs: dict[str, Any]) -> None:
        """Every logger gets the run's hyper-parameters (:func:`hparams`) now."""
        self._params = hparams(configs)
        for logger in self.loggers:
            logger.start(self._params)

    def write(self, row: dict[str, Any]) -> None:
        self._csv.writerow({k: _fmt(v) for k, v in row.items()})
        self._fh.flush()
        if "eval/tcr" in row:
            self.last_eval = f"{row['eval/tcr']:.1f}"
        scalars = _scalars(row)
        for logger in self.loggers:
            logger.log(scalars, row["env_steps"])

    def close(self, configs: dict[str, Any], last: dict[str, Any]) -> None:
        """Close the CSV; the loggers get the hyper-parameters beside the last metrics."""
        self._fh.close()
        params = self._params or hparams(configs)
        final = _scalars(last) if last else {}
        for logger in self.loggers:
            logger.close(params, final, last.get("env_steps", 0) if last else 0)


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

"""BenchMARL runs on ``stagrl/swarm``: :func:`train` (any discrete-action algorithm, then
the held-out evaluation), the :data:`RUN_FILE` record and its checks, and
:func:`load_checkpoint` / :func:`evaluate_checkpoint`, which rebuild a run from that record
without unpickling anything."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from stagrl.env.metrics import UNDEFINED
from stagrl.env.torchrl import SwarmTorchRLEnv
from stagrl.experiments.benchmarl.task import (
    LOGGED,
    StagrlTask,
    SwarmMetrics,
    TaskConfig,
    register,
    scenario_of,
)
from stagrl.utils import atomic_write, is_int

RUN_FILE = "stagrl-run.json"  # our JSON record of a run, beside BenchMARL's config.pkl
RUN_FORMAT = "stagrl-benchmarl-run-v1"
# ExperimentConfig fields build_experiment sets (devices, batches, budget, output, checkpoints)
OWN_EXPERIMENT_KEYS = frozenset(
    {
        "sampling_device", "train_device", "buffer_device", "max_n_iters", "max_n_frames",
        "on_policy_collected_frames_per_batch", "off_policy_collected_frames_per_batch",
        "on_policy_n_envs_per_worker", "off_policy_n_envs_per_worker", "loggers",
        "create_json", "save_folder", "restore_file", "restore_map_location",
        "checkpoint_interval", "checkpoint_at_end", "exclude_buffer_from_checkpoint", "render",
    }
)  # fmt: skip
# BenchMARL's loggers (torchrl.record.loggers) and the package each needs
LOGGERS = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
EVAL_SEED = 1_000_000  # held-out episode seeds, as stagrl evaluate's


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda fh: fh.write(text))


# ---------------------------------------------------------------------- training runs
def evaluate_policy(
    policy: Callable[[TensorDictBase], TensorDictBase],
    task_config: dict[str, Any],
    episodes: int = 500,
    num_envs: int = 100,
    seed: int = EVAL_SEED,
    deterministic: bool = True,
) -> dict[str, dict[str, float]]:
    """Score ``policy`` (a TorchRL policy module) on ``episodes`` episodes of seeds ``seed,
    seed+1, ...`` with argmax actions (``deterministic``) or sampled ones (the torch
    generator seeded with the batch's first episode seed before each batch of
    ``num_envs``); ``{metric: {"mean", "ci95", "n"}}`` as
    :func:`stagrl.env.metrics.summarize` (undefined episodes left out)."""
    import numpy as np
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from stagrl.env.metrics import summarize

    if episodes <= 0 or num_envs <= 0:
        raise ValueError(f"episodes and num_envs must be > 0, got {episodes}, {num_envs}")
    cfg = scenario_of(task_config)
    k = task_config.get("max_obs_tasks", TaskConfig.max_obs_tasks)
    a = task_config.get("max_global_tasks", TaskConfig.max_global_tasks)
    per: dict[str, list[float]] = {}
    done_eps = 0
    while done_eps < episodes:
        e = min(num_envs, episodes - done_eps)
        env = SwarmTorchRLEnv(
            cfg, num_envs=e, max_obs_tasks=k, max_global_tasks=a, seed=seed + done_eps
        )
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        torch.manual_seed(seed + done_eps)
        with torch.no_grad(), set_exploration_type(mode):
            rollout = env.rollout(cfg.horizon, policy=policy, break_when_any_done=False)
        info = rollout.get(("next", "info"))[:, -1]  # [E] the episodes' last step
        for key in LOGGED:
            x = info.get(f"episode_{key}").double().numpy()
            if key in ("tcr", "art", "latency"):
                x = np.where(x == UNDEFINED, math.nan, x)
            per.setdefault(key, []).extend(x.tolist())
        done_eps += e
    return summarize({key: np.asarray(v) for key, v in per.items()})


def discrete_algorithms() -> list[str]:
    """Names of BenchMARL's algorithms that support discrete actions (``mappo``, ``ippo``,
    ``masac``, ``isac``, ``qmix``, ``vdn``, ``iql`` in BenchMARL 1.5)."""
    from benchmarl.algorithms import algorithm_config_registry

    return [n for n, c in algorithm_config_registry.items() if c.supports_discrete_actions()]


def check_loggers(loggers: list[str]) -> list[str]:
    """``loggers`` if each is one of :data:`LOGGERS` and its package is installed."""
    import importlib.util

    for name in loggers:
        if name not in LOGGERS:
            raise ValueError(f"unknown logger {name!r}; known: {list(LOGGERS)}")
        module = LOGGERS[name]
        if module is not None and importlib.util.find_spec(module) is None:
            raise ValueError(f"logger {name!r} needs the {module} package: pip install {module}")
    return list(loggers)


def check_run_record(record: Any, where: str) -> dict[str, Any]:
    """The :data:`RUN_FILE` record ``record`` (read from ``where``) with its schema checked:
    ``format``, ``algorithm`` (a discrete-action BenchMARL algorithm), ``task`` (a valid
    task config), ``seed``, ``frames_per_batch``, ``num_envs`` (integers)."""
    if not isinstance(record, dict) or record.get("format") != RUN_FORMAT:
        raise ValueError(f"{where} is not a stagrl BenchMARL run record (format {RUN_FORMAT!r})")
    missing = [
        k for k in ("algorithm", "task", "seed", "frames_per_batch", "num_envs") if k not in record
    ]
    if missing:
        raise ValueError(f"{where} lacks {missing}")
    if record["algorithm"] not in discrete_algorithms():
        raise ValueError(f"{where}: unknown algorithm {record['algorithm']!r}")
    if not isinstance(record["task"], dict):
        raise ValueError(f"{where}: task must be a mapping, got {record['task']!r}")
    for key in ("seed", "frames_per_batch", "num_envs"):
        if not is_int(record[key]) or (key != "seed" and record[key] <= 0):
            raise ValueError(f"{where}: {key} must be a positive integer, got {record[key]!r}")
    scenario_of(record["task"])  # types and ranges of the task config
    check_experiment_overrides(record.get("experiment", {}))
    return record


def check_experiment_overrides(overrides: Any) -> dict[str, Any]:
    """``overrides`` if it maps fields of BenchMARL's ``ExperimentConfig`` (except the
    ones this module sets itself, :data:`OWN_EXPERIMENT_KEYS`) to JSON scalars of the
    field's type (an int where a float is wanted is fine)."""
    from benchmarl.experiment import ExperimentConfig

    if not isinstance(overrides, dict):
        raise ValueError(f"experiment overrides must be a mapping, got {overrides!r}")
    defaults = ExperimentConfig.get_from_yaml()
    for key, value in overrides.items():
        if key in OWN_EXPERIMENT_KEYS or not hasattr(defaults, key):
            raise ValueError(
                f"--experiment {key}: not an ExperimentConfig field that stagrl benchmarl "
                f"lets you set (it sets {sorted(OWN_EXPERIMENT_KEYS)} itself)"
            )
        default = getattr(defaults, key)
        ok = isinstance(value, bool) if isinstance(default, bool) else None
        if ok is None and isinstance(default, int | float):
            ok = is_int(value) if isinstance(default, int) else isinstance(value, int | float)
            ok = ok and not isinstance(value, bool) and math.isfinite(value)
        if ok is None:
            ok = isinstance(value, str | int | float | type(None))
        if not ok:
            raise ValueError(
                f"--experiment {key}={value!r}: expected {type(default).__name__}, "
                f"as the default {default!r}"
            )
    return overrides


def build_experiment(
    record: dict[str, Any],
    save_folder: Path,
    iterations: int,
    loggers: list[str],
    evaluation: bool = True,
):
    """BenchMARL's ``Experiment`` of a run record (see :func:`check_run_record`): the
    algorithm and MLP actor/critic with their yaml defaults, batches of
    ``frames_per_batch`` frames from ``num_envs`` envs on the CPU, ``iterations``
    iterations, about 5 evaluations, a checkpoint at the end (without the replay buffer)."""
    from benchmarl.algorithms import algorithm_config_registry
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    register()
    algorithm = algorithm_config_registry[record["algorithm"]].get_from_yaml()
    task = StagrlTask.SWARM.get_task(config=dict(record["task"]))
    batch, num_envs = record["frames_per_batch"], record["num_envs"]
    exp = ExperimentConfig.get_from_yaml()
    exp.sampling_device = exp.train_device = exp.buffer_device = "cpu"
    exp.max_n_iters, exp.max_n_frames = iterations, None
    exp.on_policy_collected_frames_per_batch = exp.off_policy_collected_frames_per_batch = batch
    exp.on_policy_n_envs_per_worker = exp.off_policy_n_envs_per_worker = num_envs
    exp.on_policy_minibatch_size = min(exp.on_policy_minibatch_size, batch)
    exp.off_policy_train_batch_size = min(exp.off_policy_train_batch_size, batch)
    exp.exclude_buffer_from_checkpoint = True
    exp.evaluation = evaluation
    exp.evaluation_interval = batch * max(1, iterations // 5)  # about 5 evaluations
    exp.evaluation_episodes = 4
    exp.render = False
    exp.loggers = list(loggers)
    exp.create_json = False
    exp.save_folder = str(save_folder)
    exp.checkpoint_interval = 0
    exp.checkpoint_at_end = True
    for key, value in record.get("experiment", {}).items():  # the user's overrides
        setattr(exp, key, value)
    return Experiment(
        task=task,
        algorithm_config=algorithm,
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=record["seed"],
        config=exp,
        callbacks=[SwarmMetrics()],
    )


def train(
    task_config: dict[str, Any],
    out: Path,
    frames: int,
    algorithm: str = "mappo",
    num_envs: int = 20,
    frames_per_batch: int | None = None,
    eval_episodes: int = 500,
    seed: int = 0,
    loggers: tuple[str, ...] = ("csv",),
    experiment: dict[str, Any] | None = None,
    print_fn: Callable[[str], None] | None = print,
) -> dict[str, Any]:
    """Train BenchMARL's ``algorithm`` (any of :func:`discrete_algorithms`; its yaml
    defaults) in batches of ``frames_per_batch`` frames (default one horizon of each of
    ``num_envs`` envs) for ``frames`` frames (env steps of one env; rounded up to whole
    batches), then score the policy on ``eval_episodes`` held-out episodes. Writes
    BenchMARL's folder (``loggers``' scalars, final checkpoint, and :data:`RUN_FILE`, the
    JSON record that :func:`evaluate_checkpoint` rebuilds the experiment from) and
    ``result.json`` under ``out``; returns the result. ``experiment`` overrides fields of
    BenchMARL's ``ExperimentConfig`` (e.g. ``off_policy_n_optimizer_steps``)."""
    register()
    say = print_fn if print_fn is not None else (lambda _line: None)
    if algorithm not in discrete_algorithms():
        raise ValueError(
            f"unknown or continuous-only BenchMARL algorithm {algorithm!r}; "
            f"discrete-action ones: {discrete_algorithms()}"
        )
    loggers = check_loggers(list(loggers))
    record = _new_record(
        task_config, frames, algorithm, num_envs, frames_per_batch, seed, experiment
    )
    config, batch, iters = record["task"], record["frames_per_batch"], record["iterations"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    experiment = build_experiment(record, out, iters, loggers)
    # our own record of the run, beside BenchMARL's config.pkl, which we never load
    atomic_write_text(Path(experiment.folder_name) / RUN_FILE, json.dumps(record, indent=2) + "\n")
    say(
        f"BenchMARL {algorithm} on stagrl/swarm {config}: {iters} iterations x {batch} "
        f"frames ({num_envs} envs), torch threads={torch.get_num_threads()}"
    )
    t0 = time.perf_counter()
    experiment.run()
    train_s = time.perf_counter() - t0
    say(f"trained {experiment.total_frames} frames in {train_s / 60:.1f} min; evaluating")
    metrics, sampled, eval_minutes = _held_out(experiment.policy, config, eval_episodes)
    result = {
        "algorithm": f"benchmarl-{algorithm}",
        "task": config,
        "seed": seed,
        "frames": int(experiment.total_frames),
        "iterations": iters,
        "frames_per_batch": batch,
        "num_envs": num_envs,
        "loggers": loggers,
        "experiment_overrides": record["experiment"],
        "train_minutes": train_s / 60,
        "eval_minutes": eval_minutes,
        "eval_episodes": eval_episodes,
        "eval_seeds": [EVAL_SEED, EVAL_SEED + eval_episodes - 1],
        "torch_threads": torch.get_num_threads(),
        "experiment_folder": str(experiment.folder_name),
        "metrics": metrics,
        "metrics_sampled": sampled,
    }
    atomic_write_text(out / "result.json", json.dumps(result, indent=2) + "\n")
    _say_metrics(say, eval_episodes, metrics, sampled)
    return result


def _new_record(
    task_config: dict[str, Any],
    frames: int,
    algorithm: str,
    num_envs: int,
    frames_per_batch: int | None,
    seed: int,
    experiment: dict[str, Any] | None,
) -> dict[str, Any]:
    """The :data:`RUN_FILE` record of a new :func:`train` run: the task config over the
    shipped yaml's defaults, the batch (default one horizon of each env), the iterations
    that cover ``frames`` and the checked ``ExperimentConfig`` overrides."""
    defaults = StagrlTask.SWARM.get_from_yaml().config
    config = TaskConfig(**{**defaults, **task_config}).__dict__
    cfg = scenario_of(config)
    batch = frames_per_batch or num_envs * cfg.horizon
    if frames <= 0 or batch <= 0 or num_envs <= 0:
        raise ValueError(
            f"frames, frames_per_batch and num_envs must be > 0, got {frames}, {batch}, {num_envs}"
        )
    return {
        "format": RUN_FORMAT,
        "algorithm": algorithm,
        "task": config,
        "seed": seed,
        "frames_per_batch": batch,
        "num_envs": num_envs,
        "iterations": max(1, math.ceil(frames / batch)),
        "experiment": check_experiment_overrides(dict(experiment or {})),
    }


def _held_out(policy, task_config: dict[str, Any], episodes: int) -> tuple[dict, dict, float]:
    """The policy's scores on the held-out seeds, argmax and sampled, and the minutes
    they took."""
    t1 = time.perf_counter()
    metrics = evaluate_policy(policy, task_config, episodes=episodes)
    sampled = evaluate_policy(policy, task_config, episodes=episodes, deterministic=False)
    return metrics, sampled, (time.perf_counter() - t1) / 60


def train_mappo(task_config: dict[str, Any], out: Path, frames: int, **kwargs: Any):
    """:func:`train` with BenchMARL's MAPPO."""
    return train(task_config, out, frames, algorithm="mappo", **kwargs)


def _say_metrics(say, episodes: int, argmax: dict, sampled: dict) -> None:
    for name, m in (("argmax", argmax), ("sampled", sampled)):
        say(
            f"held-out ({episodes} episodes, {name}): TCR {m['tcr']['mean']:.1f} ± "
            f"{m['tcr']['ci95']:.2f} %, ART {m['art']['mean']:.1f} s, "
            f"ACR {m['acr']['mean']:.1f} %"
        )


def load_checkpoint(checkpoint: Path):
    """BenchMARL's ``Experiment`` of a :func:`train` run, rebuilt from the run's own
    :data:`RUN_FILE` (two folders above the checkpoint) with its weights loaded by
    ``torch.load(weights_only=True)``: nothing in the folder is unpickled, so a
    ``config.pkl`` written by anyone else (BenchMARL's ``reload_from_file`` would
    unpickle it) is never read. Raises ``ValueError`` (one line) on anything else."""
    import tempfile

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ValueError(f"checkpoint {checkpoint} does not exist")
    run_file = checkpoint.parent.parent / RUN_FILE
    if not run_file.is_file():
        raise ValueError(
            f"{checkpoint} is not in a stagrl benchmarl run folder (no ../../{RUN_FILE}); "
            "BenchMARL's config.pkl is never loaded (unpickling it could run code)"
        )
    try:
        record = json.loads(run_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{run_file} is not valid JSON: {err}") from None
    record = check_run_record(record, str(run_file))
    try:
        state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types on foreign or damaged files
        raise ValueError(
            f"{checkpoint} is not a loadable checkpoint: {type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''}"
        ) from None
    with tempfile.TemporaryDirectory(prefix="stagrl-benchmarl-") as tmp:
        experiment = build_experiment(record, Path(tmp), 1, loggers=[], evaluation=False)
        try:
            experiment.load_state_dict(state)
        except (KeyError, TypeError, RuntimeError, ValueError, AttributeError) as err:
            raise ValueError(
                f"{checkpoint} does not fit the run of {run_file}: {type(err).__name__}: "
                f"{str(err).splitlines()[0] if str(err) else ''}"
            ) from None
    return experiment, record


def evaluate_checkpoint(
    checkpoint: Path,
    out: Path,
    eval_episodes: int = 500,
    print_fn: Callable[[str], None] | None = print,
) -> dict[str, Any]:
    """Score the policy of a :func:`train` checkpoint (rebuilt by :func:`load_checkpoint`)
    on the held-out seeds, argmax and sampled; writes ``out/eval.json``."""
    say = print_fn if print_fn is not None else (lambda _line: None)
    experiment, record = load_checkpoint(checkpoint)
    task_config = record["task"]
    metrics, sampled, eval_minutes = _held_out(experiment.policy, task_config, eval_episodes)
    result = {
        "algorithm": f"benchmarl-{record['algorithm']}",
        "checkpoint": str(checkpoint),
        "task": task_config,
        "frames": int(experiment.total_frames),
        "eval_minutes": eval_minutes,
        "eval_episodes": eval_episodes,
        "eval_seeds": [EVAL_SEED, EVAL_SEED + eval_episodes - 1],
        "torch_threads": torch.get_num_threads(),
        "metrics": metrics,
        "metrics_sampled": sampled,
    }
    Path(out).mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(out) / "eval.json", json.dumps(result, indent=2) + "\n")
    _say_metrics(say, eval_episodes, metrics, sampled)
    return result

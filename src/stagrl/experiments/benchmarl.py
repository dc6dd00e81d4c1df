"""The swarm scenario as a BenchMARL task, and BenchMARL runs on it (``stagrl benchmarl``).

BenchMARL (``pip install -e '.[benchmarl]'``) keeps its tasks as ``Task`` enums whose
members are built by a ``TaskClass`` from a config loaded from yaml and type-checked by a
``TaskConfig`` dataclass; ``benchmarl.environments`` lists the enums and maps
``"env/task"`` names to members. :func:`register` enters ours the same way:

* ``StagrlTask.SWARM`` (``"stagrl/swarm"``): :class:`StagrlClass` builds the batched
  :class:`~stagrl.env.torchrl.SwarmTorchRLEnv` (``batch_size = [E]``, so BenchMARL steps it
  as one vectorised env, as it does VMAS); observation ``("agents", "observation")``,
  action mask ``("agents", "action_mask")``, info ``("agents", "info")``, and the global
  ``"state"`` for centralised critics (MAPPO's).
* :class:`TaskConfig` (``stagrl_swarm_config`` in hydra's ``ConfigStore``), defaults in
  ``stagrl/data/hydra/task/stagrl/swarm.yaml``: ``preset`` (a name of :mod:`stagrl.presets`),
  optional ``num_agents`` / ``arrival_rate`` / ``horizon`` overrides, ``max_obs_tasks``
  (K) and ``max_global_tasks`` (A).

Metrics: the env's ``("info", "episode_*")`` entries reach BenchMARL's own info logging
(``collection/info/...``, means over frames); :meth:`StagrlClass.log_info` adds
``collection/episode/{tcr,art,acr,...}``, the means over the episodes that ended in the
batch, and :class:`SwarmMetrics` logs ``eval/episode/{tcr,art,acr}`` after each BenchMARL
evaluation. Undefined metrics (-1, :data:`stagrl.env.metrics.UNDEFINED`) are left out of
means.

:func:`train` runs any discrete-action BenchMARL algorithm (:func:`discrete_algorithms`;
its yaml defaults, MLP actor and critic; MAPPO by default, ``stagrl benchmarl``) and then
:func:`evaluate_policy` scores the final policy on held-out episode seeds with argmax
actions, the protocol of ``stagrl evaluate`` (seeds 1,000,000 + i). Beside BenchMARL's
``config.pkl`` it writes :data:`RUN_FILE`, a JSON record of the run;
:func:`load_checkpoint` rebuilds the experiment from that record and loads the weights
with ``torch.load(weights_only=True)``, so no pickle of a run folder is ever loaded.

BenchMARL's own command (``python -m benchmarl.run task=stagrl/swarm algorithm=...``)
finds the task through the hydra search-path plugin ``hydra_plugins.stagrl_searchpath``,
which calls :func:`register` and adds :data:`HYDRA_CONF` (``task/stagrl/swarm.yaml``).
"""

from __future__ import annotations

import copy
import json
import math
import sys
import time
import types
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from benchmarl.environments import Task, TaskClass
from benchmarl.experiment.callback import Callback
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase

from stagrl.config import ScenarioConfig
from stagrl.env.metrics import UNDEFINED
from stagrl.env.torchrl import GROUP, SwarmTorchRLEnv
from stagrl.presets import preset
from stagrl.utils import atomic_write, is_int

# hydra config folder of the task (task/stagrl/swarm.yaml), added to BenchMARL's search path
# by hydra_plugins.stagrl_searchpath so that `python -m benchmarl.run task=stagrl/swarm` works
HYDRA_CONF = Path(__file__).resolve().parent.parent / "data" / "hydra"
TASK_YAML = HYDRA_CONF / "task" / "stagrl" / "swarm.yaml"
RUN_FILE = "stagrl-run.json"  # our JSON record of a run, beside BenchMARL's config.pkl
RUN_FORMAT = "stagrl-benchmarl-run-v1"
# BenchMARL's loggers (torchrl.record.loggers) and the package each needs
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
LOGGERS = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
ENV_NAME = "stagrl"
SWARM_MODULE = f"benchmarl.environments.{ENV_NAME}.swarm"
EVAL_SEED = 1_000_000  # held-out episode seeds, as stagrl evaluate's
LOGGED = ("tcr", "art", "acr", "latency", "conflict_steps", "completed", "expired", "return")


@dataclass
class TaskConfig:
    """BenchMARL config of ``stagrl/swarm`` (type-checks the yaml, as BenchMARL's own)."""

    preset: str = "paper-n30-l0.6"
    num_agents: int | None = None  # overrides of the preset (None: the preset's)
    arrival_rate: float | None = None
    horizon: int | None = None
    max_obs_tasks: int = 16  # K observed-task slots per agent
    max_global_tasks: int = 128  # A global task slots in the critic's state

    def __post_init__(self) -> None:
        for name in ("max_obs_tasks", "max_global_tasks"):
            value = getattr(self, name)
            if not is_int(value) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")


def scenario_of(config: dict[str, Any]) -> ScenarioConfig:
    """The :class:`ScenarioConfig` a task config describes (preset plus overrides)."""
    unknown = sorted(set(config) - set(TaskConfig.__dataclass_fields__))
    if unknown:
        raise ValueError(
            f"unknown stagrl/swarm task option(s) {unknown}; "
            f"known: {list(TaskConfig.__dataclass_fields__)}"
        )
    TaskConfig(**config)  # the types and ranges of K and A
    cfg = preset(config.get("preset", TaskConfig.preset))
    changes = {
        key: config[key]
        for key in ("num_agents", "arrival_rate", "horizon")
        if config.get(key) is not None
    }
    return cfg.replace(**changes) if changes else cfg


class StagrlClass(TaskClass):
    """Builds the batched swarm env for BenchMARL (see the module docstring)."""

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
    ) -> Callable[[], EnvBase]:
        config = copy.deepcopy(self.config)
        cfg = scenario_of(config)
        k = config.get("max_obs_tasks", TaskConfig.max_obs_tasks)
        a = config.get("max_global_tasks", TaskConfig.max_global_tasks)
        return lambda: SwarmTorchRLEnv(
            cfg,
            num_envs=num_envs,
            max_obs_tasks=k,
            max_global_tasks=a,
            seed=0 if seed is None else int(seed),
            device=device,
        )

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return scenario_of(self.config).horizon

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def _group_entry(self, env: EnvBase, key: str) -> Composite:
        spec = env.full_observation_spec_unbatched
        entry = Composite({key: spec[GROUP, key].clone()}, shape=spec[GROUP].shape)
        return Composite({GROUP: entry})

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._group_entry(env, "observation")

    def action_mask_spec(self, env: EnvBase) -> Composite:
        return self._group_entry(env, "action_mask")

    def info_spec(self, env: EnvBase) -> Composite:
        return self._group_entry(env, "info")

    def state_spec(self, env: EnvBase) -> Composite:
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    @staticmethod
    def env_name() -> str:
        return ENV_NAME

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        """Means over the episodes that ended in ``batch`` of the episode metrics."""
        return {
            f"collection/episode/{key}": value
            for key, value in episode_metrics(batch.get("next")).items()
        }


class StagrlTask(Task):
    """Enum of the stagrl tasks in BenchMARL (``stagrl/swarm``)."""

    SWARM = None

    @staticmethod
    def associated_class():
        return StagrlClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        """The task with the config of ``path`` (default: the shipped
        ``stagrl/data/hydra/task/stagrl/swarm.yaml``), type-checked by :class:`TaskConfig`."""
        from benchmarl.utils import _read_yaml_config

        config = _read_yaml_config(str(TASK_YAML if path is None else path))
        config = TaskConfig(**config).__dict__
        return self.get_task(config=config)


def register() -> None:
    """Enter ``stagrl/swarm`` in BenchMARL's registries, as its own tasks are: the task
    list, ``task_config_registry`` (name -> enum member), ``_task_class_registry``
    (name -> TaskConfig) and hydra's ``ConfigStore`` (``task/stagrl_swarm_config``)."""
    import benchmarl.environments as envs

    if StagrlTask not in envs.tasks:
        envs.tasks.append(StagrlTask)
    for task in StagrlTask:
        name = f"{ENV_NAME}/{task.name.lower()}"
        envs.task_config_registry[name] = task
        envs._task_class_registry[name.replace("/", "_")] = TaskConfig
    # BenchMARL type-checks a task config with the TaskConfig of the module
    # benchmarl.environments.<env>.<task> (else it warns "loaded without type checks")
    for name in (SWARM_MODULE.rpartition(".")[0], SWARM_MODULE):
        sys.modules.setdefault(name, types.ModuleType(name, "stagrl.experiments.benchmarl"))
    sys.modules[SWARM_MODULE].TaskConfig = TaskConfig
    try:
        from hydra.core.config_store import ConfigStore
    except ImportError:  # pragma: no cover - hydra comes with benchmarl
        return
    ConfigStore.instance().store(name="stagrl_swarm_config", group="task", node=TaskConfig)


# ---------------------------------------------------------------------- metrics
def episode_metrics(next_td: TensorDictBase) -> dict[str, float]:
    """Means over the episodes that end in ``next_td`` (``[..., E]`` "next" entries of a
    rollout or batch) of ``("info", "episode_<metric>")``; UNDEFINED values are left out;
    ``{}`` if no episode ended."""
    done = next_td.get("done").squeeze(-1)  # [..., E]
    out = {}
    if not bool(done.any()):
        return out
    info = next_td.get("info")
    for key in LOGGED:
        value = info.get(f"episode_{key}")[done].double()  # [episodes]
        value = value[value != UNDEFINED] if key in ("tcr", "art", "latency") else value
        if value.numel():
            out[key] = float(value.mean())
    out["episodes"] = float(done.sum())
    return out


class SwarmMetrics(Callback):
    """Logs ``eval/episode/<metric>`` (TCR, ART, ACR, ...) after each BenchMARL evaluation."""

    def on_evaluation_end(self, rollouts: list[TensorDictBase]) -> None:
        ends = [r.get("next")[-1:] for r in rollouts]  # each rollout's last step
        values: dict[str, list[float]] = {}
        for end in ends:
            for key, value in episode_metrics(end).items():
                values.setdefault(key, []).append(value)
        to_log = {
            f"eval/episode/{key}": sum(v) / len(v) for key, v in values.items() if key != "episodes"
        }
        if to_log:
            self.experiment.logger.log(to_log, step=self.experiment.n_iters_performed)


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
    defaults = StagrlTask.SWARM.get_from_yaml().config
    config = TaskConfig(**{**defaults, **task_config}).__dict__
    cfg = scenario_of(config)
    batch = frames_per_batch or num_envs * cfg.horizon
    if frames <= 0 or batch <= 0 or num_envs <= 0:
        raise ValueError(
            f"frames, frames_per_batch and num_envs must be > 0, got {frames}, {batch}, {num_envs}"
        )
    iters = max(1, math.ceil(frames / batch))
    record = {
        "format": RUN_FORMAT,
        "algorithm": algorithm,
        "task": config,
        "seed": seed,
        "frames_per_batch": batch,
        "num_envs": num_envs,
        "iterations": iters,
        "experiment": check_experiment_overrides(dict(experiment or {})),
    }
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
    t1 = time.perf_counter()
    metrics = evaluate_policy(experiment.policy, config, episodes=eval_episodes)
    sampled = evaluate_policy(
        experiment.policy, config, episodes=eval_episodes, deterministic=False
    )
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
        "eval_minutes": (time.perf_counter() - t1) / 60,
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
    t1 = time.perf_counter()
    metrics = evaluate_policy(experiment.policy, task_config, episodes=eval_episodes)
    sampled = evaluate_policy(
        experiment.policy, task_config, episodes=eval_episodes, deterministic=False
    )
    result = {
        "algorithm": f"benchmarl-{record['algorithm']}",
        "checkpoint": str(checkpoint),
        "task": task_config,
        "frames": int(experiment.total_frames),
        "eval_minutes": (time.perf_counter() - t1) / 60,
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

"""The ``stagrl/swarm`` BenchMARL task: its config (:class:`TaskConfig`), the class that
builds the batched env (:class:`StagrlClass`), the enum (:class:`StagrlTask`), its entry
in BenchMARL's registries (:func:`register`) and the episode metrics it logs."""

from __future__ import annotations

import copy
import sys
import types
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarl.environments import Task, TaskClass
from benchmarl.experiment.callback import Callback
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase

from stagrl.config import ScenarioConfig
from stagrl.env.metrics import UNDEFINED
from stagrl.env.torchrl import GROUP, SwarmTorchRLEnv
from stagrl.presets import preset
from stagrl.utils import is_int

# hydra config folder of the task (task/stagrl/swarm.yaml), added to BenchMARL's search path
# by hydra_plugins.stagrl_searchpath so that `python -m benchmarl.run task=stagrl/swarm` works
HYDRA_CONF = Path(__file__).resolve().parents[2] / "data" / "hydra"
TASK_YAML = HYDRA_CONF / "task" / "stagrl" / "swarm.yaml"
ENV_NAME = "stagrl"
SWARM_MODULE = f"benchmarl.environments.{ENV_NAME}.swarm"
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

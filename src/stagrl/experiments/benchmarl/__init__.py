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

Where each part lives: ``task.py`` (the task, its registration and metrics), ``runs.py``
(training, evaluation, run records and checkpoints); both are re-exported here.
"""

from __future__ import annotations

from stagrl.experiments.benchmarl.runs import (
    EVAL_SEED,
    LOGGERS,
    OWN_EXPERIMENT_KEYS,
    RUN_FILE,
    RUN_FORMAT,
    atomic_write_text,
    build_experiment,
    check_experiment_overrides,
    check_loggers,
    check_run_record,
    discrete_algorithms,
    evaluate_checkpoint,
    evaluate_policy,
    load_checkpoint,
    train,
    train_mappo,
)
from stagrl.experiments.benchmarl.task import (
    ENV_NAME,
    HYDRA_CONF,
    LOGGED,
    SWARM_MODULE,
    TASK_YAML,
    StagrlClass,
    StagrlTask,
    SwarmMetrics,
    TaskConfig,
    episode_metrics,
    register,
    scenario_of,
)

__all__ = [
    "ENV_NAME",
    "EVAL_SEED",
    "HYDRA_CONF",
    "LOGGED",
    "LOGGERS",
    "OWN_EXPERIMENT_KEYS",
    "RUN_FILE",
    "RUN_FORMAT",
    "SWARM_MODULE",
    "TASK_YAML",
    "StagrlClass",
    "StagrlTask",
    "SwarmMetrics",
    "TaskConfig",
    "atomic_write_text",
    "build_experiment",
    "check_experiment_overrides",
    "check_loggers",
    "check_run_record",
    "discrete_algorithms",
    "episode_metrics",
    "evaluate_checkpoint",
    "evaluate_policy",
    "load_checkpoint",
    "register",
    "scenario_of",
    "train",
    "train_mappo",
]

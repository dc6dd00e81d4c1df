"""The trainer registry: which run-loop plug-in trains each algorithm, and :func:`train`,
the one entry point that runs it.

``stagrl.algorithms.ALGORITHMS`` names each algorithm's trainer (``AlgoSpec.trainer``);
:data:`TRAINERS` maps that name to the :class:`~stagrl.experiments.run_loop.Trainer` that
plugs into :func:`~stagrl.experiments.run_loop.run`. A trainer's ``config`` is (label,
checkpoint key, config class); the key is also its CLI flag (``--ppo``, ``--maddpg``).
``stagrl train``, ``stagrl bench train`` and :func:`train` read this table; a new trainer
is one entry in :data:`TRAINER_CLASSES` and its ``AlgoSpec.trainer`` name.

The trainers' modules are found by name and imported on first use, so they may import
this module (for :func:`train`) without an import cycle.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterator, Mapping
from typing import Any

from stagrl.algorithms import get_algorithm
from stagrl.algorithms.ppo import PPOConfig
from stagrl.config import ScenarioConfig
from stagrl.experiments.evaluate import EVAL_SEED
from stagrl.experiments.run_loop import RunConfig, Trainer, run

# trainer name -> "module:class" of its run-loop plug-in
TRAINER_CLASSES: dict[str, str] = {
    "ppo": "stagrl.experiments.train:PPOTrainer",
    "maddpg": "stagrl.experiments.train_maddpg:MADDPGTrainer",
    "scorer": "stagrl.experiments.train_scorer:ScorerTrainer",
}


class _Trainers(Mapping[str, type[Trainer]]):
    """:data:`TRAINER_CLASSES` with each class imported when first looked up."""

    def __getitem__(self, name: str) -> type[Trainer]:
        module, cls_name = TRAINER_CLASSES[name].split(":")
        cls = getattr(importlib.import_module(module), cls_name)
        if cls.trainer != name:
            raise RuntimeError(f"{TRAINER_CLASSES[name]} serves {cls.trainer!r}, not {name!r}")
        return cls

    def __iter__(self) -> Iterator[str]:
        return iter(TRAINER_CLASSES)

    def __len__(self) -> int:
        return len(TRAINER_CLASSES)


TRAINERS: Mapping[str, type[Trainer]] = _Trainers()


def trainer_for(algo: str) -> type[Trainer]:
    """The trainer class of algorithm ``algo`` (``ValueError`` if ``algo`` is unknown)."""
    return TRAINERS[get_algorithm(algo).trainer]


def config_class(algo: str) -> type[Any]:
    """The trainer config class of ``algo`` (``PPOConfig`` or ``MADDPGConfig``)."""
    return trainer_for(algo).config[2]


def config_flag(algo: str) -> str:
    """The CLI flag that overrides ``algo``'s trainer config (``--ppo`` or ``--maddpg``)."""
    return f"--{trainer_for(algo).config[1]}"


def train(
    algo: str = "stagrl",
    scenario: ScenarioConfig | None = None,
    ppo_config: PPOConfig | None = None,
    actor_config: Any = None,
    critic_config: Any = None,
    out_dir: str | os.PathLike[str] = "runs/stagrl",
    minutes: float | None = None,
    iterations: int | None = None,
    seed: int = 0,
    resume: bool = False,
    progress: bool | str = True,
    *,
    eval_every: int = 10,
    eval_episodes: int = 16,
    eval_seed: int = EVAL_SEED,
    keep_best: bool = False,
    select_on: str = "tcr",
    eval_cells: tuple[tuple[int, float], ...] | None = None,
    checkpoint_every_s: float = 300.0,
    agents_range: tuple[int, int] | None = None,
    rate_range: tuple[float, float] | None = None,
    allow_empty_replay: bool = False,
    loggers: tuple[str, ...] | None = None,
) -> dict[str, Any]:
    """Train ``algo`` with its registered trainer (PPO; MADDPG for ``"maddpg"``, whose
    config then goes in ``ppo_config``) until ``iterations`` iterations or ``minutes`` of
    training in all (both None: until interrupted); the run settings are those of
    :class:`~stagrl.experiments.run_loop.RunConfig`. Returns ``{"iteration", "env_steps",
    "wall_s", "checkpoint", "last": last CSV row}``. ``eval_every=0`` turns evaluation off.
    ``agents_range`` / ``rate_range`` train a generalist: each iteration's N / lambda are
    drawn from them (evaluation stays on ``scenario``, or on the ``eval_cells``).
    ``allow_empty_replay`` (MADDPG): resume even when ``replay.pt`` is missing or belongs to
    another iteration, with an empty replay buffer. ``loggers``: where metrics go beside
    ``progress.csv`` (:data:`~stagrl.experiments.run_log.LOGGERS`; default TensorBoard when
    installed)."""
    rc = RunConfig(
        minutes=minutes, iterations=iterations, seed=seed, resume=resume, progress=progress,
        eval_every=eval_every, eval_episodes=eval_episodes, eval_seed=eval_seed,
        keep_best=keep_best, select_on=select_on, eval_cells=eval_cells,
        checkpoint_every_s=checkpoint_every_s,
        agents_range=agents_range, rate_range=rate_range, loggers=loggers,
    )  # fmt: skip
    cls = trainer_for(algo)
    if allow_empty_replay and cls.trainer != "maddpg":
        raise ValueError(f"--allow-empty-replay applies to maddpg, not {algo}")
    plugin = cls(allow_empty_replay) if cls.trainer == "maddpg" else cls()
    return run(plugin, algo, scenario, ppo_config, actor_config, critic_config, out_dir, rc)

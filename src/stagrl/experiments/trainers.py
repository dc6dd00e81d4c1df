"""The trainer registry: which run-loop plug-in trains each algorithm.

``stagrl.algorithms.ALGORITHMS`` names each algorithm's trainer (``AlgoSpec.trainer``);
:data:`TRAINERS` maps that name to the :class:`~stagrl.experiments.run_loop.Trainer` that
plugs into :func:`~stagrl.experiments.run_loop.run`. A trainer's ``config`` is (label,
checkpoint key, config class); the key is also its CLI flag (``--ppo``, ``--maddpg``).
``stagrl train``, ``stagrl bench train`` and :func:`stagrl.experiments.train.train` read
this table; a new trainer is one entry here and its ``AlgoSpec.trainer`` name.
"""

from __future__ import annotations

from typing import Any

from stagrl.algorithms import get_algorithm
from stagrl.experiments.run_loop import Trainer
from stagrl.experiments.train import PPOTrainer
from stagrl.experiments.train_maddpg import MADDPGTrainer
from stagrl.experiments.train_scorer import ScorerTrainer

TRAINERS: dict[str, type[Trainer]] = {
    cls.trainer: cls for cls in (PPOTrainer, MADDPGTrainer, ScorerTrainer)
}


def trainer_for(algo: str) -> type[Trainer]:
    """The trainer class of algorithm ``algo`` (``ValueError`` if ``algo`` is unknown)."""
    return TRAINERS[get_algorithm(algo).trainer]


def config_class(algo: str) -> type[Any]:
    """The trainer config class of ``algo`` (``PPOConfig`` or ``MADDPGConfig``)."""
    return trainer_for(algo).config[2]


def config_flag(algo: str) -> str:
    """The CLI flag that overrides ``algo``'s trainer config (``--ppo`` or ``--maddpg``)."""
    return f"--{trainer_for(algo).config[1]}"

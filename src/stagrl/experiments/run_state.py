"""What a run keeps on disk to resume exactly: the checkpoint (its payload, atomic saves,
every random stream), ``config.json``, and the configs a resumed run reads back from its
checkpoint (given ones must match)."""

from __future__ import annotations

import copy
import os
import random
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stagrl import __version__
from stagrl.algorithms.ppo import PPOConfig
from stagrl.config import ScenarioConfig
from stagrl.experiments.run_config import train_seeds
from stagrl.policies.learned import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    RUN_FIELDS,
    check_fields,
    obs_layout,
    read_checkpoint,
)
from stagrl.utils import atomic_write

CHECKPOINT = "checkpoint.pt"


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    """Every random stream a run draws from: its generator, torch, numpy and Python's."""
    np_state = np.random.get_state()
    return {
        "generator": generator.get_state(),
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "python": random.getstate(),
    }


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """``torch.save`` to a temporary file in the same folder, then an atomic rename: a
    crash never leaves a half-written checkpoint, and the old one stays until replaced."""
    return atomic_write(path, lambda fh: torch.save(payload, fh), binary=True)


def checkpoint_payload(
    configs: dict[str, Any], learner: Any, iteration: int, env_steps: int, wall_s: float
) -> dict[str, Any]:
    """The checkpoint dict (a deep copy: later training does not change it). ``configs``
    holds ``algo``, ``seed`` and the four configs as dicts (keys ``scenario``, ``ppo``,
    ``actor_config``, ``critic_config``)."""
    return copy.deepcopy(
        {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "stagrl_version": __version__,
            "torch_version": str(torch.__version__),
            "obs_layout": obs_layout(),
            **configs,
            "iteration": iteration,
            "env_steps": env_steps,
            "wall_s": wall_s,
            **learner.state_dict(),
        }
    )


def set_rng(state: dict[str, Any], generator: torch.Generator) -> None:
    generator.set_state(state["generator"])
    torch.set_rng_state(state["torch"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def resolve_configs(
    out, resume, algo, seed, spec, scenario, algo_cfg, actor_config, critic_config,
    algo_config=("PPO config", "ppo", PPOConfig),
):  # fmt: skip
    """The run's checkpoint (``None`` for a new run) and its configs: taken from the
    checkpoint on resume (given ones must match), defaults otherwise, input widths
    calibrated for a new run of an algorithm that needs it.
    ``algo_config``: (name, checkpoint key, class) of the trainer's own config."""
    ckpt_path = out / CHECKPOINT
    saved: dict[str, Any] | None = None
    if resume:
        saved = read_checkpoint(ckpt_path, algo=algo)
        check_fields(saved, ckpt_path, {**RUN_FIELDS, algo_config[1]: dict})
        scenario, algo_cfg, actor_config, critic_config = _match_saved(
            saved, seed, scenario, algo_cfg, actor_config, critic_config, spec, algo_config
        )
    elif ckpt_path.exists():
        raise ValueError(
            f"{out} already holds a run ({CHECKPOINT}); resume it or use another output folder"
        )
    kind = algo_config[2]
    scenario = scenario if scenario is not None else ScenarioConfig()
    cfg = algo_cfg if algo_cfg is not None else kind()
    actor_config = actor_config if actor_config is not None else spec.actor_config()
    critic_config = critic_config if critic_config is not None else spec.critic_config()
    if saved is None and spec.calibrate is not None:
        # fixed input widths (MLP baselines): measured once, recorded in the configs
        actor_config, critic_config = spec.calibrate(
            actor_config, critic_config, scenario, train_seeds(seed, 0, cfg.num_envs)
        )
    for name, value, want in (
        ("scenario", scenario, ScenarioConfig),
        (f"{algo_config[1]}_config", cfg, kind),
        ("actor_config", actor_config, spec.actor_config),
        ("critic_config", critic_config, spec.critic_config),
    ):
        if not isinstance(value, want):
            raise ValueError(f"{name} must be a {want.__name__}, got {type(value).__name__}")
    return saved, scenario, cfg, actor_config, critic_config


def _match_saved(
    saved, seed, scenario, ppo_config, actor_config, critic_config, spec,
    algo_config=("PPO config", "ppo", PPOConfig),
):  # fmt: skip
    """Configs of the run being resumed; a given config must equal the saved one.
    ``algo_config``: (name, checkpoint key, class) of the trainer's own config."""
    if saved["seed"] != seed:
        raise ValueError(f"checkpoint was trained with seed {saved['seed']}, got seed {seed}")
    out = []
    for name, given, key, kind in (
        ("scenario", scenario, "scenario", ScenarioConfig),
        (algo_config[0], ppo_config, algo_config[1], algo_config[2]),
        ("actor config", actor_config, "actor_config", spec.actor_config),
        ("critic config", critic_config, "critic_config", spec.critic_config),
    ):
        stored_dict = dict(saved[key])
        if key == "ppo" and "engine" not in stored_dict:
            stored_dict["engine"] = "step"  # runs from before the decision engine
        stored = kind.from_dict(stored_dict)
        if given is not None and spec.calibrate is not None and key != algo_config[1]:
            # a width left unset (None) is calibrated by a new run: the checkpoint's holds
            unset = {k: v for k, v in stored.to_dict().items() if given.to_dict()[k] is None}
            given = kind.from_dict({**given.to_dict(), **unset})
        if given is not None and given.to_dict() != stored.to_dict():
            diff = [
                f"{k}={v!r} (checkpoint {stored.to_dict()[k]!r})"
                for k, v in given.to_dict().items()
                if stored.to_dict()[k] != v
            ]
            raise ValueError(f"checkpoint was trained with another {name}: {', '.join(diff)}")
        out.append(stored)
    return tuple(out)


def write_run_config(out: Path, configs: dict[str, Any]) -> Path:
    """``out/config.json``: every config of the run, its seed and the package versions."""
    import json

    payload = {
        **configs,
        "stagrl_version": __version__,
        "torch_version": str(torch.__version__),
        "python": sys.version.split()[0],
    }
    return atomic_write(out / "config.json", lambda fh: json.dump(payload, fh, indent=2))

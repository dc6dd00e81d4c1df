"""Scenario presets (TOML) and ``stagrl.make_env``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

import stagrl
from stagrl import ScenarioConfig, SwarmEnv, make_env
from stagrl.env.pettingzoo import SwarmParallelEnv
from stagrl.experiments.reproduce import (
    TABLE2_AGENTS,
    TABLE2_RATES,
    TABLE3_AGENTS,
    TABLE3_RATE,
    TABLE4_AGENTS,
    TABLE4_RATE,
)
from stagrl.presets import load_presets, preset, preset_names, scenario


def test_shipped_presets_are_the_paper_cells() -> None:
    cells = {(TABLE2_AGENTS, r) for r in TABLE2_RATES} | {(n, TABLE3_RATE) for n in TABLE3_AGENTS}
    cells.add((TABLE4_AGENTS, TABLE4_RATE))
    presets = {k: v for k, v in load_presets().items() if k.startswith("paper-")}
    assert {(c.num_agents, c.arrival_rate) for c in presets.values()} == cells
    for name, cfg in presets.items():
        assert name == f"paper-n{cfg.num_agents}-l{cfg.arrival_rate:g}"
        # everything else is the default scenario
        assert cfg == ScenarioConfig(num_agents=cfg.num_agents, arrival_rate=cfg.arrival_rate)
    assert preset("paper-n30-l0.6") == ScenarioConfig(num_agents=30, arrival_rate=0.6)
    assert "paper-n60-l0.8" in preset_names()


def test_scaled_presets_keep_the_paper_density() -> None:
    """``scaled-n*``: 30 agents per 4 km^2 (world side rounded to the metre) and lambda =
    0.6 N / 30, the rest the primary scenario."""
    scaled = {k: v for k, v in load_presets().items() if k.startswith("scaled-")}
    assert sorted(c.num_agents for c in scaled.values()) == [100, 300, 1000, 3000, 10000]
    for name, cfg in scaled.items():
        n = cfg.num_agents
        assert name == f"scaled-n{n}"
        assert abs(cfg.world_size**2 / n - 2000.0**2 / 30) / (2000.0**2 / 30) < 1e-3
        assert cfg.arrival_rate == pytest.approx(0.6 * n / 30)
        base = ScenarioConfig(num_agents=n, arrival_rate=cfg.arrival_rate)
        assert cfg == base.replace(world_size=cfg.world_size)


def test_scenario_from_every_kind_of_spec(tmp_path: Path) -> None:
    cfg = ScenarioConfig(num_agents=7, horizon=50)
    assert scenario(cfg) is cfg
    assert scenario(None) == ScenarioConfig()
    assert scenario({"num_agents": 7, "horizon": 50}) == cfg
    file = tmp_path / "mine.toml"
    file.write_text("num_agents = 7\nhorizon = 50\n")
    assert scenario(file) == cfg and scenario(str(file)) == cfg
    presets = tmp_path / "presets.toml"
    presets.write_text('["tiny"]\nnum_agents = 3\n\n["dense"]\nobs_radius = 1500.0\n')
    assert load_presets(presets)["tiny"].num_agents == 3
    assert preset("dense", presets).obs_radius == 1500.0


def test_bad_specs_are_clear_value_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    cases = [
        ("nope", "unknown scenario preset 'nope'; known: paper-n30-l0.4"),
        (str(tmp_path / "missing.toml"), "does not exist"),
        (42, "scenario must be a preset name"),
        ({"num_agents": 0}, "num_agents must be a positive integer"),
        ({"nosuch": 1}, "unknown field(s) ['nosuch']"),
    ]
    for spec, needle in cases:
        with pytest.raises(ValueError, match=re.escape(needle)):
            scenario(spec)
    bad.write_text("num_agents = [")
    with pytest.raises(ValueError, match="not valid TOML"):
        scenario(bad)
    bad.write_text("horizon = 0\n")
    with pytest.raises(ValueError, match="bad.toml: invalid ScenarioConfig: horizon"):
        scenario(bad)
    bad.write_text('["p"]\nnosuch = 1\n')
    with pytest.raises(ValueError, match="preset 'p'"):
        load_presets(bad)


def test_make_env_backends() -> None:
    env = make_env("paper-n20-l0.8", num_envs=3, seed=5)
    assert isinstance(env, SwarmEnv) and env.num_envs == 3 and env.cfg.num_agents == 20
    obs = env.reset()
    direct = SwarmEnv(preset("paper-n20-l0.8"), num_envs=3, seed=5).reset()
    assert torch.equal(obs["agent"], direct["agent"])
    pz = make_env({"num_agents": 4, "horizon": 20}, backend="pettingzoo", max_obs_tasks=4)
    assert isinstance(pz, SwarmParallelEnv) and pz.num_uavs == 4
    box = make_env("paper-n30-l0.6", backend="pettingzoo", observation="box")
    assert box.observation_mode == "box"
    assert stagrl.make_env is make_env
    assert make_env(kernels="torch").backend == "torch"


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"backend": "jax"}, "backend must be one of"),
        ({"num_envs": 0}, "num_envs must be a positive integer"),
        ({"seed": "x"}, "seed must be an integer"),
        ({"backend": "pettingzoo", "num_envs": 2}, "PettingZoo has no batch"),
        ({"name_or_config": "paper-n30-l0.7"}, "unknown scenario preset"),
    ],
)
def test_make_env_bad_arguments(kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        make_env(**kwargs)

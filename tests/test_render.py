"""rgb_array frames and GIF export (stagrl.env.render)."""

from __future__ import annotations

import math
import os

import imageio.v3 as iio
import matplotlib
import numpy as np
import pytest

from stagrl.config import ScenarioConfig
from stagrl.env.render import FrameRenderer, frame, render_episode
from stagrl.env.swarm_env import SwarmEnv
from stagrl.policies import Policy, apply, make_policy

TINY = ScenarioConfig(num_agents=3, arrival_rate=0.2, horizon=20)


def stepped_env(cfg: ScenarioConfig, steps: int, num_envs: int = 1) -> SwarmEnv:
    env = SwarmEnv(cfg, num_envs=num_envs)
    obs = env.reset(seed=0)
    policy = make_policy("greedy", cfg)
    for _ in range(steps):
        obs = apply(env, policy, obs)[0]
    return env


def test_frame_shape_and_dtype() -> None:
    env = stepped_env(ScenarioConfig(num_agents=6, arrival_rate=0.5, horizon=40), 25, 2)
    image = frame(env, 1)
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert image.std() > 0  # something is drawn
    with FrameRenderer(env.cfg) as renderer:
        again = renderer.draw(env, 1)
        other = renderer.draw(env, 0)
    assert np.array_equal(image, again)  # reusing the figure changes nothing
    assert not np.array_equal(image, other)
    with pytest.raises(ValueError, match="index"):
        frame(env, 2)


def test_rendering_leaves_the_matplotlib_backend_alone() -> None:
    before = matplotlib.get_backend()
    frame(stepped_env(TINY, 3), 0)
    assert matplotlib.get_backend() == before


def test_gif_of_a_tiny_episode(tmp_path) -> None:
    out = tmp_path / "episode.gif"
    metrics = render_episode(
        TINY, make_policy("greedy", TINY), seed=0, out_path=str(out), progress=False
    )
    assert os.listdir(tmp_path) == ["episode.gif"]  # no temporary file left behind
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == TINY.horizon + 1  # initial state + one per step
    assert frames.shape[-1] == 3
    assert all(isinstance(v, float) for v in metrics.values())
    assert metrics["arrived"] >= metrics["completed"] + metrics["expired"]
    assert math.isfinite(metrics["return"])

    metrics_sub = render_episode(
        TINY,
        make_policy("greedy", TINY),
        seed=0,
        out_path=str(out),
        max_steps=10,
        every=3,
        fps=4,
        progress=False,
    )
    assert iio.imread(out, index=None).shape[0] == 1 + 10 // 3
    assert os.listdir(tmp_path) == ["episode.gif"]
    assert set(metrics_sub) == set(metrics)


class Failing(Policy):
    name = "failing"

    def act(self, obs):
        if float(obs["time"][0]) >= 3:
            raise RuntimeError("policy failure")
        return make_policy("greedy", self.cfg).act(obs)


def test_failure_leaves_no_partial_file(tmp_path) -> None:
    out = tmp_path / "episode.gif"
    with pytest.raises(RuntimeError, match="policy failure"):
        render_episode(TINY, Failing(TINY), seed=0, out_path=str(out), progress=False)
    assert os.listdir(tmp_path) == []
    out.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="policy failure"):
        render_episode(TINY, Failing(TINY), seed=0, out_path=str(out), progress=False)
    assert os.listdir(tmp_path) == ["episode.gif"] and out.read_bytes() == b"old"


def test_bad_arguments(tmp_path) -> None:
    out = str(tmp_path / "x.gif")
    for kwargs in ({"every": 0}, {"fps": 0}, {"max_steps": 0}):
        with pytest.raises(ValueError):
            greedy = make_policy("greedy", TINY)
            render_episode(TINY, greedy, seed=0, out_path=out, progress=False, **kwargs)
    assert os.listdir(tmp_path) == []


def test_rendering_imports_nothing_above_the_env() -> None:
    import ast
    from pathlib import Path

    import stagrl.env.render as render

    tree = ast.parse(Path(render.__file__).read_text("utf-8"))
    names = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    names += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [m for m in names if m.startswith(("stagrl.policies", "stagrl.experiments"))]


def test_gif_of_a_rule_that_changes_the_scenario(tmp_path) -> None:
    # least-cost-reach asks for one relay hop (its env_config): the frames follow that env
    out = tmp_path / "lcr.gif"
    policy = make_policy("least-cost-reach", TINY)
    assert policy.env_config(TINY) != TINY
    render_episode(TINY, policy, seed=0, out_path=str(out), max_steps=5, progress=False)
    assert iio.imread(out, index=None).shape[0] == 6

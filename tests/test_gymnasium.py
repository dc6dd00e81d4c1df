"""The Gymnasium single-agent view (stagrl.env.gymnasium): Gymnasium's checker, the other
agents following their allocator, masked actions, seeding."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.env.gymnasium import ENV_ID, SwarmGymEnv
from stagrl.policies import make_policy

SMALL = ScenarioConfig(num_agents=4, arrival_rate=0.6, horizon=30, obs_radius=1500.0)


def test_gymnasium_env_checker() -> None:
    check_env(SwarmGymEnv(SMALL, agent=1, max_obs_tasks=6), skip_render_check=False)
    env = SwarmGymEnv(SMALL, max_obs_tasks=6, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    env.close()
    made = gymnasium.make(ENV_ID, config=SMALL, max_obs_tasks=6, render_mode="rgb_array")
    check_env(made.unwrapped, skip_render_check=False)
    assert made.unwrapped.others.name == "greedy"


def test_others_follow_their_allocator_and_the_agent_its_action() -> None:
    """Step for step, the episode of SwarmEnv with greedy's actions for the others and
    ours (idle, masked-out ones included) for agent 2."""
    env = SwarmGymEnv(SMALL, agent=2, others="greedy", max_obs_tasks=6)
    ref = SwarmEnv(SMALL.replace(max_obs_tasks=6), num_envs=1)
    greedy = make_policy("greedy", SMALL.replace(max_obs_tasks=6))
    obs, _ = env.reset(seed=7)
    want = ref.reset(seed=7)
    greedy.reset(1, [7])
    rng = np.random.default_rng(0)
    truncated, steps = False, 0
    while not truncated:
        action = int(rng.integers(0, 7))
        joint = greedy.act(want).clone()
        joint[0, 2] = action if obs["action_mask"][action] else 0
        obs, reward, terminated, truncated, info = env.step(action)
        want, ref_reward, done, _ = ref.step(joint)
        assert not terminated and truncated == bool(done[0])
        assert reward == pytest.approx(float(ref_reward[0, 2]))
        assert info["free"] == bool(want["free"][0, 2])
        steps += 1
    assert steps == SMALL.horizon
    assert info["episode_completed"] == float(ref.episode_metrics()["completed"][0])


def test_seeding_and_bad_input() -> None:
    a, b = SwarmGymEnv(SMALL, max_obs_tasks=4), SwarmGymEnv(SMALL, max_obs_tasks=4)
    assert data_equivalence(a.reset(seed=3), b.reset(seed=3))
    assert data_equivalence(a.reset(), b.reset())  # the next seed of the seeded stream
    strict = SwarmGymEnv(SMALL, max_obs_tasks=4, strict=True)
    obs, _ = strict.reset(seed=0)
    banned = np.flatnonzero(obs["action_mask"] == 0)
    if len(banned):
        with pytest.raises(ValueError, match="masked out"):
            strict.step(int(banned[0]))
    for bad in (5, -1, 1.5, np.zeros(2, dtype=int)):
        with pytest.raises(ValueError):
            a.step(bad)
    for kwargs, needle in (
        ({"agent": 4}, "agent must be"),
        ({"others": "nope"}, "unknown policy"),
        ({"others": "hungarian"}, "online allocator with local actions"),
        ({"max_obs_tasks": 0}, "max_obs_tasks"),
        ({"render_mode": "human"}, "render_mode"),
    ):
        with pytest.raises(ValueError, match=needle):
            SwarmGymEnv(SMALL, **kwargs)

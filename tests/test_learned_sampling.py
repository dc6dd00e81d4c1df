"""Sampled actions of the learned policy: legal, and independent of the batch."""

import numpy as np
import torch

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.experiments.evaluate import run_episodes
from stagrl.models import ActorConfig, make_actor
from stagrl.policies.learned import LearnedPolicy

CFG = ScenarioConfig(num_agents=4, arrival_rate=0.4, horizon=60, service_min=5.0, service_max=10.0)


def sampled_policy() -> LearnedPolicy:
    torch.manual_seed(0)
    actor = make_actor(ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16), CFG)
    return LearnedPolicy.from_actor(CFG, actor, deterministic=False)


def test_sampled_episodes_do_not_depend_on_batching():
    policy = sampled_policy()
    one = run_episodes(policy, CFG, episodes=4, seed=5, num_envs=1, progress=False)
    four = run_episodes(policy, CFG, episodes=4, seed=5, num_envs=4, progress=False)
    shifted = run_episodes(policy, CFG, episodes=2, seed=7, num_envs=2, progress=False)
    for key in ("tcr", "art", "acr", "return"):
        np.testing.assert_array_equal(one[key], four[key])
        np.testing.assert_array_equal(one[key][2:], shifted[key])


def test_sampled_actions_are_legal_and_vary():
    policy = sampled_policy()
    env = SwarmEnv(CFG, num_envs=3, seed=0)
    obs = env.reset()
    policy.reset(3, env.seeds)
    chosen = set()
    for _ in range(CFG.horizon):
        act = policy.act(obs)
        count = obs["task_mask"].sum(-1)
        assert bool(((act >= 0) & (act <= count)).all())
        chosen |= set(act[obs["free"] & (count > 0)].tolist())
        obs, *_ = env.step(act)
    assert len(chosen) >= 2  # not a constant action

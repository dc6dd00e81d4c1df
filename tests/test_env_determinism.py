"""Episode e of a batch seeded s is a pure function of s + e."""

import torch
from conftest import SMALL, greedy_actions

from stagrl import SwarmEnv


def run(cfg, num_envs, seed=None, seeds=None, steps=None):
    env = SwarmEnv(cfg, num_envs=num_envs, seed=0 if seed is None else seed)
    obs = env.reset(seeds=seeds) if seeds is not None else env.reset()
    pos, rew = [], []
    for _ in range(steps or cfg.horizon):
        obs, reward, done, info = env.step(greedy_actions(obs))
        pos.append(env.pos.clone())
        rew.append(reward.clone())
    return torch.stack(pos, 1), torch.stack(rew, 1), info


def test_same_seed_same_episode():
    a = run(SMALL, 3, seed=11)
    b = run(SMALL, 3, seed=11)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_episode_independent_of_batch_size_and_slot():
    pos1, rew1, info1 = run(SMALL, 1, seed=13)  # episode 13 alone
    pos5, rew5, info5 = run(SMALL, 5, seed=10)  # episode 13 in slot 3 of a batch of 5
    pos_x, rew_x, _ = run(SMALL, 2, seeds=[99, 13])  # slot 1, other neighbour
    assert torch.equal(pos1[0], pos5[3]) and torch.equal(rew1[0], rew5[3])
    assert torch.equal(pos1[0], pos_x[1]) and torch.equal(rew1[0], rew_x[1])
    for key, value in info1["episode"].items():
        assert torch.allclose(value[0], info5["episode"][key][3], equal_nan=True), key


def test_different_seeds_differ():
    pos, rew, _ = run(SMALL, 2, seed=0, steps=20)
    assert not torch.equal(pos[0], pos[1])


def test_reset_moves_on_to_next_seeds():
    env = SwarmEnv(SMALL, num_envs=2, seed=4)
    env.reset()
    assert env.seeds == [4, 5]
    env.reset()
    assert env.seeds == [6, 7]
    env.reset(seed=4)
    assert env.seeds == [4, 5]

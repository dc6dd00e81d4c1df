"""Episode e of a batch seeded s is a pure function of s + e."""

import torch
from conftest import SMALL, greedy_actions

from stagrl import ScenarioConfig, SwarmEnv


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


def test_observation_matches_its_spec() -> None:
    # every key of SwarmEnv's observation is in OBS_SPEC with its dtype, shape and padding,
    # and the env module's docstring table lists exactly those keys with those shapes
    import re

    from stagrl.env import swarm_env
    from stagrl.env.observation import OBS_SPEC
    from stagrl.policies import make_policy

    cfg = ScenarioConfig(num_agents=6, arrival_rate=1.0, horizon=40)
    env, greedy = SwarmEnv(cfg, num_envs=3, seed=2), make_policy("greedy", cfg)
    obs = env.reset()
    greedy.reset(3)
    for _ in range(25):
        obs, _, _, _ = env.step(greedy.act(obs))
    assert set(obs) == {key.name for key in OBS_SPEC if not key.optional}
    every = cfg.replace(
        service_intent=True, num_task_types=2, speed_classes=[[0.5, 25.0, 5.0], [0.5, 20.0, 4.0]]
    )  # every optional key on
    obs_opt = SwarmEnv(every, num_envs=3, seed=2).reset()
    assert set(obs_opt) == {key.name for key in OBS_SPEC}
    e, n = 3, cfg.num_agents
    k, a = obs["task_mask"].shape[-1], obs["global_task_mask"].shape[-1]
    assert k > 0 and a > 0
    slot_pad = ~obs["task_mask"]  # [E, N, K]
    task_pad = ~obs["global_task_mask"]  # [E, A]
    for key in OBS_SPEC:
        x = obs[key.name] if not key.optional else obs_opt[key.name]
        if key.optional:
            k_opt, a_opt = obs_opt["task_mask"].shape[-1], obs_opt["global_task_mask"].shape[-1]
            assert x.dtype == key.dtype, key.name
            assert tuple(x.shape) == key.shape(e, n, k_opt, a_opt), key.name
            continue
        assert x.dtype == key.dtype, key.name
        assert tuple(x.shape) == key.shape(e, n, k, a), key.name
        pad = {"slot": slot_pad, "task": task_pad}.get(key.scope)
        if pad is not None and bool(pad.any()):
            assert bool((x[pad] == key.pad).all()), key.name
    table = dict(re.findall(r"^``(\w+)``\s+(\[[^\]]*\])", swarm_env.__doc__, re.MULTILINE))
    assert set(table) == {key.name for key in OBS_SPEC}
    letters = {"agent": "[E, N", "slot": "[E, N, K", "action": "[E, N, K+1", "task": "[E, A",
               "env": "[E"}  # fmt: skip
    for key in OBS_SPEC:
        width = "" if key.width is None else f", {key.width}"
        assert table[key.name] == letters[key.scope] + width + "]", key.name

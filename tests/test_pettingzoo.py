"""PettingZoo conformance of the ParallelEnv adapter (stagrl.env.pettingzoo)."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from pettingzoo.test import parallel_api_test, parallel_seed_test

from stagrl.config import ScenarioConfig
from stagrl.env.metrics import UNDEFINED
from stagrl.env.pettingzoo import parallel_env

SMALL = ScenarioConfig(num_agents=4, arrival_rate=0.3, horizon=40)
# dense: every agent sees most of the world, so a small cap drops tasks
DENSE = ScenarioConfig(num_agents=5, arrival_rate=1.5, horizon=30, obs_radius=1500.0)


def masked_random(env, obs, rng: np.random.Generator) -> dict[str, int]:
    """A uniformly random allowed action per live agent."""
    return {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in env.agents}


def rollout(env, seed: int, action_seed: int) -> list:
    rng = np.random.default_rng(action_seed)
    obs, infos = env.reset(seed=seed)
    trace = [(obs, infos)]
    while env.agents:
        step = env.step(masked_random(env, obs, rng))
        obs = step[0]
        trace.append(step)
    return trace


def test_parallel_api() -> None:
    parallel_api_test(parallel_env(SMALL, max_obs_tasks=8, seed=0), num_cycles=SMALL.horizon + 5)


@pytest.mark.parametrize("horizon", [30, 40, None])
def test_parallel_seed(horizon) -> None:
    # short horizons: some infos are read before any task completed (undefined metrics)
    cfg = SMALL.replace(horizon=horizon) if horizon else ScenarioConfig()
    parallel_seed_test(lambda: parallel_env(cfg, max_obs_tasks=8))


def test_infos_are_flat_numeric_and_nan_free() -> None:
    env = parallel_env(SMALL, max_obs_tasks=8, seed=0)
    trace = rollout(env, seed=4, action_seed=2)
    keys = None
    for step in trace:
        infos = step[-1]
        for info in infos.values():
            keys = keys or set(info)
            assert set(info) == keys  # the same flat keys at every step
            for key, value in info.items():
                assert isinstance(value, bool | int | float), (key, value)
                assert value == value, key  # no NaN
    first = trace[0][-1]["uav_0"]
    assert first["episode_tcr"] == UNDEFINED and first["episode_art"] == UNDEFINED
    assert first["episode_over"] is False
    # the last step's flat metrics are SwarmEnv's episode metrics, NaN -> UNDEFINED
    metrics = env.env.episode_metrics()
    last = trace[-1][-1]["uav_3"]
    for key, value in metrics.items():
        x = float(value[0])
        assert last[f"episode_{key}"] == (UNDEFINED if x != x else x), key


def test_same_seed_same_episode_over_the_whole_horizon() -> None:
    # parallel_seed_test stops after one step; compare full episodes here
    first = rollout(parallel_env(SMALL, max_obs_tasks=8, seed=5), seed=11, action_seed=0)
    again = rollout(parallel_env(SMALL, max_obs_tasks=8, seed=99), seed=11, action_seed=0)
    assert len(first) == len(again) == SMALL.horizon + 1
    for a, b in zip(first[:-1], again[:-1], strict=True):
        assert data_equivalence(a, b, exact=True)
    other = rollout(parallel_env(SMALL, max_obs_tasks=8), seed=12, action_seed=0)
    assert not data_equivalence(first[0][0], other[0][0])


def test_reset_without_seed_moves_on_and_reseeding_repeats() -> None:
    env = parallel_env(SMALL, max_obs_tasks=8, seed=3)
    obs3, _ = env.reset()
    obs4, _ = env.reset()
    again3, _ = env.reset(seed=3)
    assert data_equivalence(obs3, again3, exact=True)
    assert not data_equivalence(obs3, obs4)


def test_observations_stay_in_their_spaces_over_a_rollout() -> None:
    env = parallel_env(DENSE, max_obs_tasks=6, seed=0)
    trace = rollout(env, seed=1, action_seed=1)
    steps = 0
    for step in trace:
        obs, infos = step[0], step[-1]
        for agent, o in obs.items():
            assert env.observation_space(agent).contains(o), agent
            assert o["action_mask"][0] == 1
            present = o["observation"][-env.max_obs_tasks :]
            # a free agent may pick exactly the observed slots; a committed one only idles
            expected = present.astype(np.int8) if infos[agent]["free"] else 0
            assert np.array_equal(o["action_mask"][1:], np.broadcast_to(expected, present.shape))
        steps += 1
    assert steps == DENSE.horizon + 1
    rewards, terminations, truncations, infos = trace[-1][1:]
    assert set(truncations) == set(env.possible_agents) and all(truncations.values())
    assert not any(terminations.values())
    assert all(isinstance(r, float) for r in rewards.values())
    assert env.agents == []
    assert isinstance(infos["uav_0"]["episode_tcr"], float)
    assert infos["uav_0"]["episode_over"] is True
    env.reset(seed=1)
    assert env.state_space.contains(env.state())
    assert env.state().shape == (DENSE.num_agents * env.obs_dim,)


def test_dropped_counter_under_a_tiny_cap() -> None:
    # idle everywhere: trajectories do not depend on the cap, so the uncapped env's counts
    # tell how many tasks the cap of 1 must drop
    capped = parallel_env(DENSE, max_obs_tasks=1, seed=0)
    wide = parallel_env(DENSE, max_obs_tasks=256, seed=0)
    assert capped.env.cfg.max_obs_tasks == 1
    (obs_c, info_c), (obs_w, info_w) = capped.reset(seed=2), wide.reset(seed=2)
    total = 0
    while True:  # every observation, the one at the horizon included
        seen = np.array([obs_w[a]["observation"][-256:].sum() for a in obs_w])
        expect = int(np.clip(seen - 1, 0, None).sum())
        assert all(info_c[a]["dropped_obs_tasks"] == expect for a in info_c)
        assert all(info_w[a]["dropped_obs_tasks"] == 0 for a in info_w)
        for a in obs_c:  # the kept slot is the nearest one
            np.testing.assert_array_equal(
                obs_c[a]["observation"][:14], obs_w[a]["observation"][:14]
            )
        total += expect
        if not capped.agents:
            break
        idle = dict.fromkeys(capped.agents, 0)
        obs_c, _, _, _, info_c = capped.step(idle)
        obs_w, _, _, _, info_w = wide.step(idle)
    assert total > 0
    assert capped.env.metrics.sums["dropped"][0] == total


def test_masked_out_actions_raise_when_strict() -> None:
    env = parallel_env(DENSE, max_obs_tasks=4, seed=0, strict=True)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    found = False
    while env.agents and not found:
        for agent in env.agents:
            banned = np.flatnonzero(obs[agent]["action_mask"] == 0)
            if len(banned):
                actions = dict.fromkeys(env.agents, 0)
                actions[agent] = int(banned[-1])
                with pytest.raises(ValueError, match="masked out"):
                    env.step(actions)
                found = True
                break
        obs = env.step(masked_random(env, obs, rng))[0]
    assert found
    env.reset(seed=0)
    idle = dict.fromkeys(env.agents, 0)
    for bad in (-1, 5, 2.0, True, np.zeros(2, dtype=int)):
        with pytest.raises(ValueError):
            env.step({**idle, "uav_0": bad})
    with pytest.raises(ValueError, match="missing"):
        env.step({a: 0 for a in env.agents[1:]})
    with pytest.raises(ValueError, match="unexpected"):
        env.step({**idle, "uav_99": 0})


def test_committed_agent_may_only_idle() -> None:
    env = parallel_env(DENSE, max_obs_tasks=4, seed=0, strict=True)
    obs, infos = env.reset(seed=0)
    while env.agents:
        busy = [a for a in env.agents if not infos[a]["free"]]
        if busy:
            break
        actions = {a: 1 if obs[a]["action_mask"][1] else 0 for a in env.agents}
        obs, _, _, _, infos = env.step(actions)
    assert busy, "no agent committed in the rollout"
    agent = busy[0]
    assert obs[agent]["action_mask"].tolist() == [1, 0, 0, 0, 0]
    assert infos[agent]["target"] >= 0
    with pytest.raises(ValueError, match="committed"):
        env.step({**dict.fromkeys(env.agents, 0), agent: 1})


def test_masked_out_actions_are_the_no_op_by_default() -> None:
    """A forbidden action (a committed agent's choice, an empty slot) plays as 0."""
    env = parallel_env(DENSE, max_obs_tasks=4, seed=0)
    ref = parallel_env(DENSE, max_obs_tasks=4, seed=0)
    obs, _ = env.reset(seed=3)
    ref.reset(seed=3)
    rng = np.random.default_rng(0)
    replaced = 0
    while env.agents:
        actions = {a: int(rng.integers(0, 5)) for a in env.agents}  # ignores the mask
        legal = {a: act if obs[a]["action_mask"][act] else 0 for a, act in actions.items()}
        replaced += sum(legal[a] != actions[a] for a in actions)
        step, want = env.step(actions), ref.step(legal)
        assert data_equivalence(step, want)
        obs = step[0]
    assert replaced > 0
    env.reset(seed=0)
    with pytest.raises(ValueError, match="out of range"):
        env.step({**dict.fromkeys(env.agents, 0), "uav_0": 5})


def test_unmasked_space_sampling_is_legal() -> None:
    env = parallel_env(DENSE, max_obs_tasks=8, seed=0)
    obs, _ = env.reset(seed=4)
    for agent in env.agents:
        env.action_space(agent).seed(0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        assert all(obs[a]["action_mask"][actions[a]] for a in env.agents)
        obs = env.step(actions)[0]


def test_bad_arguments_and_render() -> None:
    with pytest.raises(ValueError, match="max_obs_tasks"):
        parallel_env(SMALL, max_obs_tasks=0)
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env(SMALL, render_mode="window")
    env = parallel_env(SMALL, max_obs_tasks=4, seed=0, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, 0))
    image = env.render()
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    env.close()
    with pytest.warns(UserWarning, match="render_mode"):
        assert parallel_env(SMALL, max_obs_tasks=4).render() is None


# ----------------------------------------------------------------------------- box mode
def masked_random_box(env, infos, rng: np.random.Generator) -> dict[str, int]:
    """Box mode: the mask is in the infos."""
    return {a: int(rng.choice(np.flatnonzero(infos[a]["action_mask"]))) for a in env.agents}


def test_box_mode_api_and_seed_tests() -> None:
    parallel_api_test(
        parallel_env(SMALL, max_obs_tasks=8, seed=0, observation="box"),
        num_cycles=SMALL.horizon + 5,
    )
    parallel_seed_test(lambda: parallel_env(SMALL, max_obs_tasks=8, observation="box"))


def test_box_mode_is_the_dict_observation_with_the_mask_in_infos() -> None:
    box = parallel_env(DENSE, max_obs_tasks=6, seed=0, observation="box")
    dic = parallel_env(DENSE, max_obs_tasks=6, seed=0)
    (obs_b, info_b), (obs_d, info_d) = box.reset(seed=3), dic.reset(seed=3)
    rng = np.random.default_rng(0)
    while True:
        for a in box.possible_agents:
            assert box.observation_space(a).contains(obs_b[a])
            np.testing.assert_array_equal(obs_b[a], obs_d[a]["observation"])
            np.testing.assert_array_equal(info_b[a]["action_mask"], obs_d[a]["action_mask"])
            assert {k: v for k, v in info_b[a].items() if k != "action_mask"} == info_d[a]
        if not box.agents:
            break
        actions = masked_random_box(box, info_b, rng)
        obs_b, rew_b, _, _, info_b = box.step(actions)
        obs_d, rew_d, _, _, info_d = dic.step(actions)
        assert rew_b == rew_d


def test_box_mode_one_action_space_whose_sample_is_legal_for_every_agent() -> None:
    env = parallel_env(DENSE, max_obs_tasks=8, seed=0, observation="box")
    space = env.action_space("uav_0")
    assert all(env.action_space(a) is space for a in env.possible_agents)
    obs, infos = env.reset(seed=4)
    space.seed(0)
    drawn = set()
    while env.agents:
        actions = {a: space.sample() for a in env.agents}  # one space for everyone
        assert all(infos[a]["action_mask"][actions[a]] for a in env.agents)
        drawn |= set(actions.values())
        obs, _, _, _, infos = env.step(actions)
    assert drawn == {0} or len(drawn) > 1  # whatever it drew was legal for all
    with pytest.raises(ValueError, match="observation"):
        parallel_env(SMALL, observation="graph")


def test_supersuit_wrappers_whole_episode_with_masked_random_actions() -> None:
    import supersuit as ss

    k = 6
    base = parallel_env(DENSE, max_obs_tasks=k, seed=0, observation="box")
    env = ss.flatten_v0(base)
    env = ss.pad_observations_v0(env)
    env = ss.normalize_obs_v0(env, env_min=-1.0, env_max=1.0)
    env = ss.frame_stack_v1(env, 3)
    width = base.observation_space("uav_0").shape[0]
    assert env.observation_space("uav_0").shape == (3 * width,)
    obs, infos = env.reset(seed=1)
    rng = np.random.default_rng(1)
    steps = 0
    while env.agents:
        for a, o in obs.items():
            assert o.shape == (3 * width,) and env.observation_space(a).contains(o), a
        obs, rewards, terms, truncs, infos = env.step(masked_random_box(env, infos, rng))
        steps += 1
    assert steps == DENSE.horizon and all(truncs.values()) and not any(terms.values())


def test_pettingzoo_env_to_vec_env_whole_episode_with_masked_random_actions() -> None:
    import supersuit as ss

    base = parallel_env(DENSE, max_obs_tasks=6, seed=0, observation="box")
    vec = ss.pettingzoo_env_to_vec_env_v1(base)
    n = DENSE.num_agents
    assert vec.num_envs == n
    obs, infos = vec.reset(seed=2)
    assert obs.shape == (n, base.obs_dim)
    rng = np.random.default_rng(2)
    episodes_ended = 0
    for step in range(DENSE.horizon + 3):  # past the end: the vec env resets by itself
        masks = [info["action_mask"] for info in infos]
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        obs, rewards, terms, truncs, infos = vec.step(actions)
        assert obs.shape == (n, base.obs_dim) and rewards.shape == (n,)
        assert not terms.any()
        if truncs.all():
            episodes_ended += 1
            assert step == DENSE.horizon - 1
            assert all("terminal_observation" in info for info in infos)
        else:
            assert not truncs.any()
    assert episodes_ended == 1
    # the vec env's single action space samples legal actions for every agent
    vec.action_space.seed(0)
    for _ in range(5):
        actions = np.array([vec.action_space.sample() for _ in range(n)])
        assert all(info["action_mask"][act] for info, act in zip(infos, actions, strict=True))
        obs, rewards, terms, truncs, infos = vec.step(actions)


# ----------------------------------------------------------------------------- AEC, TorchRL
def test_aec_constructors_pass_api_and_render_tests() -> None:
    from pettingzoo.test import api_test, render_test
    from pettingzoo.utils.wrappers import OrderEnforcingWrapper

    from stagrl.env import pettingzoo as pz

    assert isinstance(pz.env(config=SMALL, max_obs_tasks=8), OrderEnforcingWrapper)
    assert not isinstance(pz.raw_env(config=SMALL, max_obs_tasks=8), OrderEnforcingWrapper)
    api_test(pz.env(config=SMALL, max_obs_tasks=8, seed=0), num_cycles=SMALL.horizon + 5)
    tiny = ScenarioConfig(num_agents=2, arrival_rate=0.3, horizon=10)
    render_test(
        lambda render_mode=None: pz.env(config=tiny, max_obs_tasks=4, render_mode=render_mode)
    )
    human = parallel_env(tiny, max_obs_tasks=4, seed=0, render_mode="human")
    human.reset(seed=0)
    assert human.render() is None  # no display here: nothing shown
    human.close()


def test_torchrl_pettingzoo_wrapper_random_play_across_an_episode_end() -> None:
    """TorchRL's own wrapper and random policy (which ignores the mask) play as they come."""
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    tiny = ScenarioConfig(num_agents=3, arrival_rate=1.0, horizon=12, obs_radius=1500.0)
    env = PettingZooWrapper(parallel_env(tiny, max_obs_tasks=4, seed=0), use_mask=True)
    check_env_specs(env)
    rollout = env.rollout(2 * tiny.horizon + 3, break_when_any_done=False)
    assert rollout.batch_size == (2 * tiny.horizon + 3,)
    assert int(rollout.get(("next", "done")).sum()) == 2  # two episode ends, reset after each

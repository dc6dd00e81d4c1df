"""The batched TorchRL env: specs, equality with SwarmEnv, determinism, caps, errors."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from stagrl import ScenarioConfig, SwarmEnv, make_env
from stagrl.env import flat
from stagrl.env.metrics import UNDEFINED
from stagrl.env.torchrl import EPISODE_KEYS, GROUP, SwarmTorchRLEnv

SMALL = ScenarioConfig(num_agents=4, arrival_rate=0.4, horizon=60)
# dense: every agent sees most of the world, so small caps drop tasks
DENSE = ScenarioConfig(num_agents=5, arrival_rate=1.5, horizon=40, obs_radius=1500.0)


def first_allowed(td) -> torch.Tensor:
    """A deterministic per-agent policy on the TorchRL observation: the nearest task if
    allowed, else idle."""
    return td.get((GROUP, "action_mask"))[..., 1].long()  # [E, N]


def play(env: SwarmTorchRLEnv, steps: int) -> list:
    """Observations and rewards of ``steps`` steps under :func:`first_allowed`."""
    td = env.reset()
    trace = [td.get((GROUP, "observation")).clone()]
    for _ in range(steps):
        td.set((GROUP, "action"), first_allowed(td))
        out, td = env.step_and_maybe_reset(td)
        trace.append(out.get(("next", GROUP, "reward")).clone())
        trace.append(out.get(("next", GROUP, "observation")).clone())
    return trace


@pytest.mark.parametrize("num_envs", [1, 3])
def test_check_env_specs(num_envs: int) -> None:
    env = SwarmTorchRLEnv(SMALL, num_envs=num_envs, max_obs_tasks=6, max_global_tasks=16)
    check_env_specs(env)
    check_env_specs(SwarmTorchRLEnv(DENSE, num_envs=2, max_obs_tasks=2, max_global_tasks=3))


def test_shapes_and_spec_contents() -> None:
    e, n, k, a = 3, SMALL.num_agents, 6, 16
    env = SwarmTorchRLEnv(SMALL, num_envs=e, max_obs_tasks=k, max_global_tasks=a)
    assert env.batch_size == torch.Size([e])
    assert env.group_map == {GROUP: [f"uav_{i}" for i in range(n)]}
    td = env.reset()
    assert td.get((GROUP, "observation")).shape == (e, n, flat.obs_dim(k))
    assert td.get((GROUP, "action_mask")).shape == (e, n, k + 1)
    assert td.get("state").shape == (e, flat.state_dim(n, a))
    assert set(td.get("info").keys()) == {"dropped_obs_tasks", "dropped_global_tasks"} | set(
        EPISODE_KEYS
    )
    assert env.full_action_spec[GROUP, "action"].space.n == k + 1
    assert env.reward_keys == [(GROUP, "reward")]


def test_equals_swarm_env_step_by_step() -> None:
    # same seed and actions: the TorchRL tensors are the flat views of SwarmEnv's
    k, a = 6, 16
    env = SwarmTorchRLEnv(SMALL, num_envs=2, max_obs_tasks=k, max_global_tasks=a, seed=7)
    native = SwarmEnv(SMALL.replace(max_obs_tasks=k), num_envs=2, seed=7)
    td, obs = env.reset(), native.reset()
    for step in range(SMALL.horizon):
        assert torch.equal(td.get((GROUP, "observation")), flat.local_observation(obs, k))
        assert torch.equal(td.get((GROUP, "action_mask")), flat.action_mask(obs, k))
        assert torch.equal(td.get("state"), flat.global_state(obs, a)[0])
        actions = first_allowed(td)
        td.set((GROUP, "action"), actions)
        td = env.step(td)
        obs, reward, done, info = native.step(actions)
        nxt = td.get("next")
        assert torch.equal(nxt.get((GROUP, "reward")).squeeze(-1), reward)
        assert bool(nxt.get("done").all()) == (step == SMALL.horizon - 1) == bool(done.all())
        td = nxt
    for key, value in info["episode"].items():
        got = td.get(("info", f"episode_{key}"))
        want = torch.nan_to_num(value, nan=UNDEFINED).float()
        assert torch.equal(got, want), key


def test_episode_independent_of_batch_size_and_slot() -> None:
    # (after the automatic reset each env moves on by E seeds, so only the first episode
    # is the same one)
    steps = SMALL.horizon
    alone = play(SwarmTorchRLEnv(SMALL, num_envs=1, max_obs_tasks=6, seed=13), steps)
    batch = play(SwarmTorchRLEnv(SMALL, num_envs=4, max_obs_tasks=6, seed=10), steps)
    for a, b in zip(alone, batch, strict=True):
        assert torch.equal(a[0], b[3])
    again = play(SwarmTorchRLEnv(SMALL, num_envs=1, max_obs_tasks=6, seed=14), 3)
    assert not torch.equal(alone[0], again[0])


def test_set_seed_and_reset_move_on() -> None:
    env = SwarmTorchRLEnv(SMALL, num_envs=2, max_obs_tasks=6)
    env.set_seed(20)
    first = env.reset().get((GROUP, "observation")).clone()  # seeds 20, 21
    second = env.reset().get((GROUP, "observation")).clone()  # seeds 22, 23
    env.set_seed(21)
    third = env.reset().get((GROUP, "observation"))  # seeds 21, 22
    assert torch.equal(first[1], third[0]) and torch.equal(second[0], third[1])


def test_infos_flat_and_nan_free_with_undefined_at_start() -> None:
    env = SwarmTorchRLEnv(SMALL, num_envs=2, max_obs_tasks=6)
    rollout = env.rollout(2 * SMALL.horizon, break_when_any_done=False)  # random, masked
    info = rollout.get(("next", "info"))
    for key in info.keys():
        value = info.get(key)
        assert value.dtype == torch.float32 and not torch.isnan(value).any(), key
    start = env.reset().get("info")
    assert (start.get("episode_tcr") == UNDEFINED).all()
    assert (start.get("episode_art") == UNDEFINED).all()
    end = info[:, SMALL.horizon - 1]  # the last step of the first episodes
    assert (end.get("episode_arrived") > 0).all() and not math.isnan(end.get("episode_tcr")[0])


def test_caps_are_padding_and_counted() -> None:
    k, a = 2, 3
    env = SwarmTorchRLEnv(DENSE, num_envs=2, max_obs_tasks=k, max_global_tasks=a, seed=1)
    native = SwarmEnv(DENSE.replace(max_obs_tasks=k), num_envs=2, seed=1)
    wide = SwarmEnv(DENSE, num_envs=2, seed=1)  # no cap: how many the caps must drop
    td, obs, full = env.reset(), native.reset(), wide.reset()
    dropped_obs = dropped_global = 0
    for _ in range(DENSE.horizon):
        seen = full["task_mask"].sum(-1)  # [E, N]
        want_obs = (seen - k).clamp_min(0).sum(1).float()
        open_ = full["global_task_mask"].sum(1)  # [E]
        want_global = (open_ - a).clamp_min(0).float()
        assert torch.equal(td.get(("info", "dropped_obs_tasks")), want_obs)
        assert torch.equal(td.get(("info", "dropped_global_tasks")), want_global)
        present = td.get("state")[:, -a:]  # [E, A] presence bits
        assert torch.equal(present.sum(1), open_.clamp(max=a).float())
        dropped_obs += int(want_obs.sum())
        dropped_global += int(want_global.sum())
        td.set((GROUP, "action"), torch.zeros(2, DENSE.num_agents, dtype=torch.long))
        td = env.step(td).get("next")
        obs, *_ = native.step(torch.zeros(2, DENSE.num_agents, dtype=torch.long))
        full, *_ = wide.step(torch.zeros(2, DENSE.num_agents, dtype=torch.long))
    assert dropped_obs > 0 and dropped_global > 0
    assert td.get(("info", "episode_dropped_obs")).sum() == native.metrics.sums["dropped"].sum()


def test_bad_actions_and_arguments() -> None:
    env = SwarmTorchRLEnv(DENSE, num_envs=2, max_obs_tasks=4, strict=True)
    td = env.reset()
    mask = td.get((GROUP, "action_mask"))
    banned = (~mask).nonzero()
    assert len(banned)
    ei, ai, act = (int(v) for v in banned[0])
    actions = torch.zeros(2, DENSE.num_agents, dtype=torch.long)
    actions[ei, ai] = act
    with pytest.raises(ValueError, match="masked out"):
        env.step(td.set((GROUP, "action"), actions))
    for strict in (True, False):
        env.strict = strict
        for bad in (torch.full_like(actions, -1), torch.full_like(actions, 5)):
            with pytest.raises(ValueError, match="out of range"):
                env.step(td.set((GROUP, "action"), bad))
    with pytest.raises(ValueError, match="reset together"):
        env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))
    for kwargs, needle in (
        ({"num_envs": 0}, "num_envs"),
        ({"max_obs_tasks": 0}, "max_obs_tasks"),
        ({"max_global_tasks": -1}, "max_global_tasks"),
        ({"seed": 1.5}, "seed"),
        ({"device": "meta"}, "device"),
        ({"config": {"num_agents": 3}}, "ScenarioConfig"),
    ):
        with pytest.raises(ValueError, match=needle):
            SwarmTorchRLEnv(**{"config": SMALL, **kwargs})


def test_make_env_torchrl() -> None:
    env = make_env("paper-n30-l0.6", num_envs=2, backend="torchrl", max_obs_tasks=4)
    assert isinstance(env, SwarmTorchRLEnv) and env.batch_size == torch.Size([2])
    assert env.cfg.num_agents == 30 and env.cfg.arrival_rate == 0.6


def test_masked_out_actions_are_the_no_op_by_default() -> None:
    """A committed agent's action or an empty slot plays as 0, step for step."""
    env = SwarmTorchRLEnv(DENSE, num_envs=2, max_obs_tasks=4, seed=3)
    ref = SwarmTorchRLEnv(DENSE, num_envs=2, max_obs_tasks=4, seed=3)
    td, want = env.reset(), ref.reset()
    gen = torch.Generator().manual_seed(0)
    replaced = 0
    for _ in range(DENSE.horizon):
        actions = torch.randint(0, 5, (2, DENSE.num_agents), generator=gen)  # [E, N]
        allowed = td.get((GROUP, "action_mask")).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        replaced += int((~allowed & (actions > 0)).sum())
        td = env.step(td.set((GROUP, "action"), actions)).get("next")
        legal = torch.where(allowed, actions, 0)
        want = ref.step(want.set((GROUP, "action"), legal)).get("next")
        assert (td == want).all()
    assert replaced > 0


def _small_env() -> SwarmTorchRLEnv:
    return SwarmTorchRLEnv(
        SMALL.replace(horizon=15), num_envs=2, max_obs_tasks=4, max_global_tasks=8
    )


@pytest.mark.parametrize("action_mask", [False, True])
def test_torchrls_random_collector_across_episode_ends(action_mask: bool) -> None:
    """TorchRL's ``SyncDataCollector(env, policy=None)`` (its random policy), with and
    without the ``ActionMask`` transform, over three episodes."""
    from torchrl.collectors import SyncDataCollector
    from torchrl.envs import ActionMask, TransformedEnv

    env = _small_env()
    if action_mask:
        env = TransformedEnv(env, ActionMask((GROUP, "action"), (GROUP, "action_mask")))
    collector = SyncDataCollector(env, policy=None, frames_per_batch=20, total_frames=90)
    batches = list(collector)
    collector.shutdown()
    done = sum(int(b.get(("next", "done")).sum()) for b in batches)
    assert sum(b.numel() for b in batches) >= 90 and done == 2 * 3  # 2 envs x 3 episodes
    # its draws ignore the mask (with the transform too): a strict env refuses them
    strict = _small_env()
    strict.strict = True
    if action_mask:
        strict = TransformedEnv(strict, ActionMask((GROUP, "action"), (GROUP, "action_mask")))
    collector = SyncDataCollector(strict, policy=None, frames_per_batch=20, total_frames=90)
    with pytest.raises(ValueError, match="masked out"):
        list(collector)
    collector.shutdown()


def test_torchrls_multi_sync_collector_across_episode_ends(monkeypatch) -> None:
    """``MultiSyncDataCollector`` over two worker processes, random policy, episode ends."""
    import multiprocessing

    import torchrl.collectors._multi_base as multi_base
    from torchrl.collectors import MultiSyncDataCollector

    # forked workers (TorchRL's default is spawn, seconds of imports per worker)
    fork = multiprocessing.get_context("fork")
    monkeypatch.setattr(multi_base, "_get_mp_ctx", lambda start_method=None: fork)
    collector = MultiSyncDataCollector(
        [_small_env, _small_env], policy=None, frames_per_batch=40, total_frames=160
    )
    try:
        done = sum(int(b.get(("next", "done")).sum()) for b in collector)
    finally:
        collector.shutdown()
    assert done >= 4  # each worker's 2 envs ended at least one episode


def reference_local_observation(obs: dict, k: int) -> torch.Tensor:
    """The flat local observation as first written (zeros, then one copy per part)."""
    seen = obs["task_mask"]
    e, n, kk = seen.shape
    out = torch.zeros(e, n, flat.obs_dim(k))
    out[..., :6] = obs["agent"]
    slots = torch.cat([obs["tasks"], obs["edges"], obs["claims"]], dim=-1)
    out[..., 6 : 6 + kk * flat.SLOT_FEATURES] = slots.reshape(e, n, -1)
    start = 6 + k * flat.SLOT_FEATURES
    out[..., start : start + kk] = seen
    return out


def reference_output(env: SwarmTorchRLEnv, obs: dict, dropped_obs: torch.Tensor) -> TensorDict:
    """The env's output TensorDict as first written (validated TensorDicts, one
    nan_to_num per metric), without the reward and done entries."""
    e, n, k, a = env.num_envs, env.num_agents, env.max_obs_tasks, env.max_global_tasks
    state, dropped_global = flat.global_state(obs, a)
    info = {"dropped_obs_tasks": dropped_obs, "dropped_global_tasks": dropped_global.float()}
    for key, value in env.sim.episode_metrics().items():
        info[f"episode_{key}"] = torch.nan_to_num(value, nan=UNDEFINED).float()
    agent_info = TensorDict({"free": obs["free"], "in_service": obs["in_service"]}, (e, n))
    agents = {
        "observation": reference_local_observation(obs, k),
        "action_mask": flat.action_mask(obs, k),
        "info": agent_info,
    }
    return TensorDict(
        {GROUP: TensorDict(agents, (e, n)), "state": state, "info": TensorDict(info, (e,))}, (e,)
    )


def assert_same(td, ref) -> None:
    """Same keys in the same order, same dtypes and shapes, same values."""
    keys = list(td.keys(True, True))
    assert keys == list(ref.keys(True, True))
    for key in keys:
        got, want = td.get(key), ref.get(key)
        assert got.dtype == want.dtype and got.shape == want.shape, key
        assert torch.equal(got, want), key


@pytest.mark.parametrize("config", [SMALL, DENSE], ids=["small", "dense"])
def test_output_equals_the_reference_construction(config: ScenarioConfig) -> None:
    # fixed seeds; DENSE drops tasks at both caps, SMALL pads
    env = SwarmTorchRLEnv(config, num_envs=3, max_obs_tasks=4, max_global_tasks=8, seed=11)
    td = env.reset()
    ref = reference_output(env, env.sim._obs, env.sim.metrics.sums["dropped"].float())
    assert_same(td.exclude("done", "terminated", "truncated"), ref)
    assert list(td.keys())[-3:] == ["done", "terminated", "truncated"]
    for step in range(config.horizon + 2):  # across the episode end and the reset
        td.set((GROUP, "action"), first_allowed(td))
        out, nxt = env.step_and_maybe_reset(td)
        step_out = out.get("next")
        ref = reference_output(env, env.sim._obs, env.sim._dropped.float())
        if step != config.horizon - 1:  # at the horizon the reset replaced the sim's obs
            got = step_out.exclude((GROUP, "reward"), "done", "terminated", "truncated")
            assert_same(got, ref)
        assert list(step_out.keys())[-3:] == ["done", "truncated", "terminated"]
        assert list(step_out.get(GROUP).keys()) == ["observation", "action_mask", "info", "reward"]
        assert step_out.get((GROUP, "reward")).dtype == torch.float32
        td = nxt


@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "torch"])
@pytest.mark.parametrize(("slots", "global_width"), [(0, 0), (2, 3), (4, 9)])
def test_flat_views_kernel_equals_the_reference(
    slots: int, global_width: int, compiled: bool, monkeypatch
) -> None:
    # K' = slots of K = 4 observed slots, A' = global_width against A = 5 global slots:
    # padding, an exact fit and a cut; global tasks a strided slice as SwarmEnv's are
    if not compiled:  # as without numba: the torch functions
        monkeypatch.setattr(flat._backend, "_kernels", None)
    e, n, k, a = 2, 3, 4, 5
    g = torch.Generator().manual_seed(slots * 10 + global_width)
    obs = {
        "agent": torch.rand(e, n, 6, generator=g),
        "tasks": torch.rand(e, n, slots, 5, generator=g),
        "edges": torch.rand(e, n, slots, 3, generator=g),
        "claims": torch.rand(e, n, slots, 3, generator=g),
        "task_mask": torch.rand(e, n, slots, generator=g) < 0.7,
        "free": torch.rand(e, n, generator=g) < 0.5,
        "global_tasks": torch.rand(e, global_width + 2, 6, generator=g)[:, :global_width],
        "global_task_mask": torch.rand(e, global_width, generator=g) < 0.8,
    }
    local, mask, state, dropped = flat.views(obs, k, a)
    want_state, want_dropped = flat.global_state(obs, a)
    for got, want in (
        (local, reference_local_observation(obs, k)),
        (local, flat.local_observation(obs, k)),
        (mask, flat.action_mask(obs, k)),
        (state, want_state),
        (dropped, want_dropped),
    ):
        assert got.dtype == want.dtype and torch.equal(got, want)
    if slots:
        with pytest.raises(ValueError, match="more than max_obs_tasks"):
            flat.views(obs, slots - 1, a)

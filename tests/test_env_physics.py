"""Physics and task-lifecycle invariants over random rollouts."""

import numpy as np
import pytest
import torch
from conftest import SMALL, greedy_actions, random_actions

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.env.dynamics import integrate
from stagrl.env.tasks import arrival_times, sample_episode


def rollout(cfg, num_envs=4, seed=0, record=True):
    env = SwarmEnv(cfg, num_envs=num_envs, seed=seed, record_events=record)
    obs = env.reset()
    gen = torch.Generator().manual_seed(seed)
    trace = []
    done = torch.zeros(num_envs, dtype=torch.bool)
    while not bool(done.all()):
        pos, vel = env.pos.clone(), env.vel.clone()
        obs, reward, done, info = env.step(random_actions(obs, gen))
        trace.append((pos, vel, env.pos.clone(), env.vel.clone(), obs, reward))
    return env, trace, info


@pytest.fixture(scope="module")
def small_rollout():
    return rollout(SMALL)


def test_speed_acceleration_and_bounds(small_rollout):
    env, trace, _ = small_rollout
    cfg = env.cfg
    task_pos = env.tasks.pos  # [E, M, 2]
    for pos0, vel0, pos1, vel1, _, _ in trace:
        speed = torch.linalg.vector_norm(vel1, dim=-1)
        assert float(speed.max()) <= cfg.v_max + 1e-4
        assert float(pos1.min()) >= 0.0 and float(pos1.max()) <= cfg.world_size
        dv = torch.linalg.vector_norm(vel1 - vel0, dim=-1)
        # eq. 4: position moved by the old velocity unless the agent was placed on its goal
        stepped = torch.linalg.vector_norm(pos1 - pos0 - vel0 * cfg.dt, dim=-1) < 1e-3
        snapped = (speed == 0) & ~stepped
        assert bool((dv[~snapped] <= cfg.a_max * cfg.dt + 1e-4).all())
        # a snap puts the agent exactly on a goal: its home or a task
        for e, i in snapped.nonzero().tolist():
            p = pos1[e, i]
            on_home = torch.allclose(p, env.home[e, i])
            on_task = bool((torch.linalg.vector_norm(task_pos[e] - p, dim=-1) < 1e-3).any())
            assert on_home or on_task


def test_agent_features_normalised(small_rollout):
    _, trace, _ = small_rollout
    for *_, obs, _ in trace:
        a = obs["agent"]
        assert a.shape[-1] == 6
        assert float(a[..., :2].min()) >= 0 and float(a[..., :2].max()) <= 1
        assert float(a[..., 2:4].abs().max()) <= 1 + 1e-5
        assert float(a[..., 4].abs().max()) <= 1 + 1e-6


def test_expiry_exactly_at_deadline_and_service_duration(small_rollout):
    env, _, _ = small_rollout
    dt = env.cfg.dt
    starts = {}
    n_expire = n_complete = 0
    for ev in env.events:
        if ev["kind"] == "start":
            assert ev["t"] <= ev["deadline"] + 1e-4  # service must start by the deadline
            assert ev["t"] >= ev["arrival"]
            starts[(ev["env"], ev["task"])] = ev
        elif ev["kind"] == "expire":
            n_expire += 1
            assert ev["t"] - dt <= ev["deadline"] < ev["t"]  # first step past the deadline
            assert (ev["env"], ev["task"]) not in starts
        elif ev["kind"] == "complete":
            n_complete += 1
            s = starts[(ev["env"], ev["task"])]
            assert s["agent"] == ev["agent"]
            on_site = ev["t"] - s["t"]
            assert ev["service"] - 1e-3 <= on_site < ev["service"] + dt  # tau_req on site
    assert n_expire > 0 and n_complete > 0


def test_agent_stays_on_site_during_service(small_rollout):
    env, trace, _ = small_rollout
    for _, _, pos1, vel1, obs, _ in trace:
        serving = obs["in_service"]
        tp = env.task_positions(obs["target"])
        assert torch.allclose(pos1[serving], tp[serving], atol=1e-3)
        assert bool((vel1[serving] == 0).all())


def test_observation_contract(small_rollout):
    env, trace, _ = small_rollout
    r = env.cfg.obs_radius
    for _, _, pos1, _, obs, _ in trace:
        mask, ids = obs["task_mask"], obs["task_id"]
        k = mask.shape[-1]
        assert obs["action_mask"].shape[-1] == k + 1 and bool(obs["action_mask"][..., 0].all())
        assert bool((ids[~mask] == -1).all()) and bool((ids[mask] >= 0).all())
        tp = env.task_positions(ids)  # [E, N, K, 2]
        d = torch.linalg.vector_norm(pos1.unsqueeze(2) - tp, dim=-1)
        assert bool((d[mask] <= r + 1e-3).all())
        # nearest first, left aligned
        d = d.masked_fill(~mask, float("inf"))
        assert bool((d[..., 1:] >= d[..., :-1] - 1e-4).all())
        # edge distance feature matches eq. 12
        assert torch.allclose(obs["edges"][..., 2][mask], d[mask] / r, atol=1e-4)
        assert bool((obs["tasks"][~mask] == 0).all())


def test_every_observable_task_is_observed():
    """No observed task is dropped: brute force over the global list."""
    cfg = SMALL
    env2 = SwarmEnv(cfg, num_envs=2, seed=5)
    obs = env2.reset()
    gen = torch.Generator().manual_seed(1)
    for _ in range(60):
        obs, *_ = env2.step(random_actions(obs, gen))
        gpos = obs["global_tasks"][..., :2] * cfg.world_size
        unserved = obs["global_task_mask"] & (obs["global_tasks"][..., 5] == 0)
        for e in range(2):
            for i in range(cfg.num_agents):
                d = torch.linalg.vector_norm(gpos[e] - env2.pos[e, i], dim=-1)
                want = set(obs["global_task_id"][e][unserved[e] & (d <= cfg.obs_radius)].tolist())
                got = set(obs["task_id"][e, i][obs["task_mask"][e, i]].tolist())
                assert want == got


def test_cap_counts_dropped_tasks():
    cfg = SMALL.replace(max_obs_tasks=1, obs_radius=1500.0)
    env = SwarmEnv(cfg, num_envs=2, seed=3)
    obs = env.reset()
    dropped = 0
    for _ in range(40):
        obs, _, _, info = env.step(torch.zeros(2, cfg.num_agents, dtype=torch.long))
        assert obs["task_mask"].shape[-1] <= 1
        dropped += int(info["dropped_obs_tasks"].sum())
    assert dropped > 0


def test_out_of_range_and_bad_actions():
    env = SwarmEnv(SMALL, num_envs=2, seed=0)
    obs = env.reset()
    count = obs["task_mask"].sum(-1)
    bad = count.clone() + 1
    with pytest.raises(ValueError, match="out of range"):
        env.step(bad)
    with pytest.raises(ValueError, match="out of range"):
        env.step(torch.full_like(count, -1))
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(3, SMALL.num_agents, dtype=torch.long))
    with pytest.raises(ValueError, match="integers"):
        env.step(torch.zeros(2, SMALL.num_agents))
    with pytest.raises(ValueError, match="num_envs"):
        SwarmEnv(SMALL, num_envs=0)


def test_committed_agents_ignore_actions():
    env = SwarmEnv(SMALL.replace(obs_radius=3000.0), num_envs=1, seed=0)
    obs = env.reset()
    for _ in range(30):
        obs, *_ = env.step(greedy_actions(obs))
        if bool((~obs["free"] & ~obs["in_service"]).any()):
            break
    committed = ~obs["free"]
    assert bool(committed.any())
    before = obs["target"].clone()
    huge = torch.where(committed, 999, 0)  # ignored for committed agents
    obs, *_ = env.step(huge)
    keep = committed & ~obs["free"]
    assert bool((obs["target"][keep] == before[keep]).all())


def test_arrive_controller_stops_on_goal():
    pos = torch.tensor([[0.0, 0.0]])
    vel = torch.zeros(1, 2)
    goal = torch.tensor([[300.0, 400.0]])
    steps = 0
    for steps in range(1, 101):  # noqa: B007
        pos, vel, arrived = integrate(pos, vel, goal, 25.0, 5.0, 1.0, 5.0, 2000.0)
        if bool(arrived.all()):
            break
    assert bool(arrived.all()) and torch.equal(pos, goal) and float(vel.abs().max()) == 0
    assert 20 <= steps <= 31  # 500 m at <= 25 m/s with 5 m/s^2 ramps


def test_arrival_process_rate_and_ramp():
    cfg = ScenarioConfig(arrival_rate=0.6)
    rng = np.random.default_rng(0)
    times = np.concatenate([arrival_times(cfg, rng) for _ in range(400)])
    assert len(times) / 400 == pytest.approx(0.6 * 300, rel=0.02)
    first, second = (times < 150).sum(), (times >= 150).sum()
    # lambda(t) = lambda (0.5 + t/T): first half carries 3/8 of the mass, second 5/8
    assert first / len(times) == pytest.approx(3 / 8, abs=0.01)
    assert second / len(times) == pytest.approx(5 / 8, abs=0.01)
    ep = sample_episode(cfg, 7)
    assert np.all(np.diff(ep.arrival) >= 0) and np.all(ep.arrival == np.floor(ep.arrival))
    lo, hi = ep.deadline - ep.arrival, ep.service
    assert lo.min() >= 40 and lo.max() <= 120 and hi.min() >= 40 and hi.max() <= 80

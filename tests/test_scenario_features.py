"""The scenario features of ours (docs/scenario.md, *Heterogeneous fleet*, *Lossy radio*):
their rules on small hand-made episodes, their draws, determinism with them on, and the
allocators' support declarations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.config import FEATURES
from stagrl.env.radio import uniforms
from stagrl.env.tasks import ACTIVE, COMPLETED, IN_SERVICE, TaskTable, class_counts
from stagrl.experiments.evaluate import run_episodes
from stagrl.policies import POLICIES, make_policy
from stagrl.policies.base import check_supports, unsupported
from stagrl.presets import preset

SMALL = ScenarioConfig(num_agents=8, arrival_rate=0.5, horizon=60)
ALL_ON = SMALL.replace(
    speed_classes=[[0.5, 25.0, 5.0], [0.5, 12.0, 2.0]],
    num_task_types=2,
    radio_loss=0.4,
    radio_latency=2,
    relay_hops=1,
    relay_claims=True,
)


def _hand_env(cfg, agents, tasks, backend="auto", seed=0):
    """A one-env episode with agents at ``agents`` ``[(x, y, type)]`` (at rest, at home) and
    tasks ``[(x, y, type, deadline, service)]``, all arrived at t = 0."""
    env = SwarmEnv(cfg, num_envs=1, seed=seed, backend=backend)
    env.reset()
    m = len(tasks) + 1  # one padding column
    inf = math.inf
    env.tasks = TaskTable(
        arrival=torch.tensor([[0.0] * len(tasks) + [inf]]),
        pos=torch.tensor([[[x, y] for x, y, *_ in tasks] + [[0.0, 0.0]]]),
        deadline=torch.tensor([[t[3] for t in tasks] + [inf]]),
        service=torch.tensor([[t[4] for t in tasks] + [1.0]]),
        count=torch.tensor([len(tasks)]),
        type=torch.tensor([[t[2] for t in tasks] + [-1]]) if cfg.num_task_types else None,
    )
    env.num_task_slots = m
    env.status = torch.full((1, m), ACTIVE, dtype=torch.int8)
    env.start_time = torch.full((1, m), math.nan)
    env.end_time = torch.full((1, m), math.nan)
    env.server = torch.full((1, m), -1, dtype=torch.long)
    env.home = torch.tensor([[[x, y] for x, y, _ in agents]])
    env.pos = env.home.clone()
    if cfg.num_task_types:
        env.fleet.agent_type = torch.tensor([[k for *_, k in agents]])
    if env.fleet.radio is not None:
        env.fleet.radio.sent.clear()
    env._obs = env._observe()
    return env


# ---------------------------------------------------------------------- capability types
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_wrong_type_arrives_first_but_cannot_serve(backend: str) -> None:
    """Agent 0 (type 0) sits on a task of type 1 and commits to it: it is on site from the
    first step and never starts; agent 1 (type 1), 100 m away, arrives later and serves it;
    agent 0 then loses its target (the task is served by another)."""
    cfg = ScenarioConfig(num_agents=2, horizon=40, num_task_types=2)
    env = _hand_env(cfg, [(1000.0, 1000.0, 0), (1100.0, 1000.0, 1)], [(1000.0, 1000.0, 1, 90, 5)],
                    backend)  # fmt: skip
    obs, *_ = env.step(torch.tensor([[1, 1]]))
    assert obs["target"].tolist() == [[0, 0]] and not bool(obs["in_service"].any())
    started = None
    for step in range(2, 20):
        obs, *_ = env.step(torch.zeros(1, 2, dtype=torch.long))
        assert not bool(obs["in_service"][0, 0])  # the wrong type never serves
        if started is None and int(env.status[0, 0]) == IN_SERVICE:
            started = step
    # from rest, |dv| <= 5 m/s per step and eq. 4's old velocity: after s steps at most
    # 5 s (s - 1) / 2 m flown, so the 95 m to the arrival radius take 7 steps at the earliest
    assert started == 7
    assert int(env.server[0, 0]) == 1 and int(env.status[0, 0]) == COMPLETED
    assert int(obs["target"][0, 0]) == -1  # freed when agent 1 started


def test_type_blind_actions_never_get_a_wrong_server() -> None:
    """Whatever the actions (here: every free agent takes its nearest slot, blind to types),
    every task started is started by an agent of its type."""
    cfg = preset("suite/hetero").replace(horizon=80)
    env = SwarmEnv(cfg, num_envs=3, seed=11)
    obs = env.reset()
    served = 0
    real = torch.arange(env.num_task_slots) < env.tasks.count.unsqueeze(1)  # [E, M]
    for _ in range(cfg.horizon):
        nearest = obs["task_mask"].any(-1).long()  # slot 1 when any is observed
        obs, *_ = env.step(nearest)
        who = env.server  # [E, M] agent that started each task (-1 none)
        started = (who >= 0) & real  # (the padding column is a scatter sink)
        types = env.fleet.agent_type.gather(1, who.clamp_min(0))  # [E, M]
        assert bool((types[started] == env.tasks.type[started]).all())
        served = int(started.sum())
    assert served > 10
    # the observation's types are the env's
    ids = obs["task_id"]
    slot_types = env.tasks.type.gather(1, ids.clamp_min(0).flatten(1)).view_as(ids)
    assert torch.equal(torch.where(ids >= 0, slot_types, -1), obs["task_type"])


def test_type_aware_rules_pick_only_their_type() -> None:
    cfg = preset("suite/hetero").replace(horizon=50)
    for name in ("greedy", "least-cost-reach-cover", "auction-cover"):
        policy = make_policy(name, cfg)
        env = SwarmEnv(policy.env_config(cfg), num_envs=2, seed=3)
        obs = env.reset()
        policy.reset(2)
        picks = 0
        for _ in range(cfg.horizon):
            out = policy.act(obs)
            actions = out[0] if isinstance(out, tuple) else out
            chose = obs["free"] & (actions > 0)
            if bool(chose.any()):
                slot = (actions - 1).clamp_min(0).unsqueeze(-1)
                picked = obs["task_type"].gather(-1, slot).squeeze(-1)
                assert bool((picked[chose] == obs["agent_type"][chose]).all()), name
                picks += int(chose.sum())
            obs, *_ = env.step(*out) if isinstance(out, tuple) else env.step(out)
        assert picks > 5, name


def test_draws() -> None:
    assert class_counts([0.5, 0.5], 7).tolist() == [4, 3]
    assert class_counts([0.2, 0.3, 0.5], 30).tolist() == [6, 9, 15]
    assert class_counts([1 / 3] * 3, 10).sum() == 10
    env = SwarmEnv(ALL_ON, num_envs=2, seed=5)
    env.reset()
    for e in range(2):  # types as evenly manned as N allows, classes by their fractions
        assert np.bincount(env.fleet.agent_type[e].numpy()).tolist() == [4, 4]
        assert sorted(env.fleet.agent_v_max[e].tolist()) == [12.0] * 4 + [25.0] * 4
    assert not torch.equal(env.fleet.agent_type[0], env.fleet.agent_type[1])


# ---------------------------------------------------------------------- speed classes
def test_each_agent_keeps_to_its_own_speed_limit() -> None:
    cfg = ScenarioConfig(
        num_agents=6, horizon=40, speed_classes=[[0.5, 25.0, 5.0], [0.5, 10.0, 2.0]]
    )
    env = SwarmEnv(cfg, num_envs=2, seed=1)
    obs = env.reset()
    vmax = env.fleet.agent_v_max
    assert torch.equal(obs["agent_kin"][..., 0], vmax / 25.0)
    top = torch.zeros_like(vmax)
    for _ in range(30):  # everyone flies home and back: send them to the far corner
        prev = env.vel.clone()
        obs, *_ = env.step(torch.zeros(2, 6, dtype=torch.long), torch.full((2, 6, 2), 1.0))
        speed = torch.linalg.vector_norm(env.vel, dim=-1)
        dv = torch.linalg.vector_norm(env.vel - prev, dim=-1)
        assert bool((speed <= vmax + 1e-4).all())
        assert bool((dv <= env.fleet.agent_a_max * cfg.dt + 1e-4).all())
        top = torch.maximum(top, speed)
    assert bool((top > vmax - 0.5).all())  # each reaches its own limit, no more


# ---------------------------------------------------------------------- lossy radio
@pytest.mark.parametrize("latency", [0, 2])
def test_a_lost_intent_message_is_lost_for_exactly_the_drawn_steps(latency: int) -> None:
    """Agent 1 flies to a task that agent 0 observes: agent 0's ``claimed`` flag for it at
    step s is exactly whether agent 1's message of step s - latency (target set from step 1
    on) was delivered by the draw of (seed, s - latency, receiver 0, sender 1)."""
    cfg = ScenarioConfig(num_agents=2, horizon=30, radio_loss=0.5, radio_latency=latency)
    seed = 17
    env = _hand_env(cfg, [(1000.0, 1000.0, 0), (1000.0, 1300.0, 0)],
                    [(1200.0, 1000.0, 0, 200, 60)], seed=seed)  # fmt: skip
    seen = []
    actions = torch.tensor([[0, 1]])
    for s in range(1, 18):
        obs, *_ = env.step(actions)
        actions = torch.zeros(1, 2, dtype=torch.long)
        assert int(obs["target"][0, 1]) == 0 and not bool(obs["in_service"][0, 1])
        sent = s - latency
        expect = sent >= 1 and bool(uniforms([seed], sent, 2)[0, 0, 1] >= 0.5)
        seen.append(expect)
        assert bool(obs["claims"][0, 0, 0, 0] > 0) == expect, s
    assert any(seen) and not all(seen[latency:])  # both deliveries and drops were drawn


def test_drops_are_a_function_of_seed_step_and_link() -> None:
    a = uniforms([3, 4, 5], 7, 6)
    assert np.array_equal(a[2], uniforms([5], 7, 6)[0])
    assert not np.array_equal(a[0], a[1]) and not np.array_equal(a, uniforms([3, 4, 5], 8, 6))
    assert 0.4 < float((uniforms(list(range(20)), 3, 30) < 0.5).mean()) < 0.6


# ---------------------------------------------------------------------- determinism
def _trajectory(cfg, backend, num_envs, seed, steps=40):
    policy = make_policy("least-cost-reach", cfg)
    env = SwarmEnv(policy.env_config(cfg), num_envs=num_envs, seed=seed, backend=backend)
    obs = env.reset()
    policy.reset(num_envs)
    out = []
    for _ in range(steps):
        obs, reward, *_ = env.step(policy.act(obs))
        out.append((env.pos.clone(), obs["claims"].clone(), reward.clone()))
    return out


def test_features_on_same_episode_whatever_batch_and_backend() -> None:
    big = _trajectory(ALL_ON, "numba", 3, 20)
    one = _trajectory(ALL_ON, "numba", 1, 22)
    ref = _trajectory(ALL_ON, "torch", 3, 20)
    for (p3, c3, r3), (p1, c1, r1), (pt, ct, rt) in zip(big, one, ref, strict=True):
        k = c1.shape[2]  # K is the batch's widest list: the rest of episode 22's is padding
        assert torch.equal(p3[2:], p1) and torch.equal(c3[2:, :, :k], c1)
        assert torch.equal(r3[2:], r1) and not bool(c3[2:, :, k:].any())
        assert torch.equal(p3, pt) and torch.equal(c3, ct) and torch.equal(r3, rt)


def test_neutral_settings_change_nothing() -> None:
    """One capability type (everyone serves everything), one speed class at the scenario's
    limits and a radio that loses nothing in practice give the episode of the paper's
    scenario (torch backend: per-agent limits integrate by torch in every backend)."""
    base = SMALL.replace(relay_hops=1, relay_claims=True)
    neutral = base.replace(num_task_types=1, speed_classes=[[1.0, 25.0, 5.0]], radio_loss=1e-12)
    for (p0, c0, r0), (p1, c1, r1) in zip(
        _trajectory(base, "torch", 2, 4), _trajectory(neutral, "torch", 2, 4), strict=True
    ):
        assert torch.equal(p0, p1) and torch.equal(c0, c1) and torch.equal(r0, r1)


# ---------------------------------------------------------------------- support declarations
def test_every_allocator_declares_what_it_supports() -> None:
    for name, cls in POLICIES.items():
        assert isinstance(cls.supports, frozenset) and cls.supports <= set(FEATURES), name
    assert POLICIES["greedy-eta"].supports == frozenset()  # not inherited
    for name in ("least-cost-reach", "least-cost-reach-cover", "greedy", "greedy-intent"):
        assert POLICIES[name].supports == set(FEATURES)
    for name in ("auction-cover", "match", "match-cover"):
        assert POLICIES[name].supports == {"speed_classes", "task_types"}
    cfg = preset("suite/radio-lossy")
    assert unsupported(POLICIES["match-cover"], cfg) == ["radio_loss", "radio_latency"]
    with pytest.raises(ValueError, match="^hungarian does not support the scenario feature "):
        check_supports(POLICIES["hungarian"], preset("suite/hetero"))
    with pytest.raises(ValueError, match="auction-cover does not support .* radio_loss"):
        run_episodes("auction-cover", cfg, 1, 0, progress=False)
    check_supports(POLICIES["hungarian"], ScenarioConfig())  # the paper's scenario: all run


def test_config_validation() -> None:
    for bad, needle in [
        ({"speed_classes": [[0.5, 25.0, 5.0]]}, "sum to 1"),
        ({"speed_classes": [[1.0, 30.0, 5.0]]}, "v_max must be in"),
        ({"speed_classes": [[1.0, 20.0]]}, "list of [fraction, v_max, a_max]"),
        ({"num_task_types": -1}, "num_task_types"),
        ({"radio_loss": 1.0}, "radio_loss"),
        ({"radio_latency": 1.5}, "radio_latency"),
        ({"radio_loss": 0.1, "service_intent": True}, "service_intent with a lossy radio"),
    ]:
        with pytest.raises(ValueError, match=needle.replace("[", r"\[")):
            ScenarioConfig(**bad)
    assert ScenarioConfig().features() == frozenset()
    assert preset("suite/all").features() == set(FEATURES)

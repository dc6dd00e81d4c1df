"""Metrics recomputed by hand from the event log of small episodes."""

import math

import pytest
import torch
from conftest import SMALL, greedy_actions, random_actions

from stagrl import SwarmEnv
from stagrl.env.metrics import mean_ci, summarize


@pytest.mark.parametrize("policy", ["greedy", "random"])
def test_metrics_match_event_log(policy):
    cfg = SMALL
    env = SwarmEnv(cfg, num_envs=3, seed=21, record_events=True)
    obs = env.reset()
    gen = torch.Generator().manual_seed(0)
    total = torch.zeros(3)
    for _ in range(cfg.horizon):
        act = greedy_actions(obs) if policy == "greedy" else random_actions(obs, gen)
        obs, reward, done, info = env.step(act)
        total += reward.sum(1)
    ep = info["episode"]
    for e in range(3):
        evs = [v for v in env.events if v.get("env") == e]
        starts = {v["task"]: v for v in evs if v["kind"] == "start"}
        done_tasks = [v for v in evs if v["kind"] == "complete"]
        expired = [v for v in evs if v["kind"] == "expire"]
        assert ep["completed"][e] == len(done_tasks) and ep["expired"][e] == len(expired)
        tcr = 100 * len(done_tasks) / (len(done_tasks) + len(expired))
        art = sum(starts[v["task"]]["t"] - v["arrival"] for v in done_tasks) / len(done_tasks)
        lat = sum(v["t"] - v["arrival"] for v in done_tasks) / len(done_tasks)
        assert float(ep["tcr"][e]) == pytest.approx(tcr)
        assert float(ep["art"][e]) == pytest.approx(art, abs=1e-4)
        assert float(ep["latency"][e]) == pytest.approx(lat, abs=1e-4)
        arrived = int((env.tasks.arrival[e] <= env.t).sum())
        assert ep["arrived"][e] == arrived
        assert ep["open"][e] == arrived - len(done_tasks) - len(expired)
        # ACR from the per-step targets
        targeting = shared = conflict_steps = 0
        for snap in (v for v in env.events if v["kind"] == "targets"):
            tg, tr = snap["target"][e], snap["travelling"][e]
            ids = tg[tr].tolist()
            targeting += len(ids)
            dup = sum(1 for t in ids if ids.count(t) >= 2)
            shared += dup
            conflict_steps += dup > 0
        want = 100 * shared / targeting if targeting else 0.0
        assert float(ep["acr"][e]) == pytest.approx(want)
        assert float(ep["conflict_steps"][e]) == pytest.approx(100 * conflict_steps / cfg.horizon)
    assert torch.allclose(ep["return"].float(), total, atol=1e-3)


def test_greedy_conflicts_exist_and_tcr_in_range():
    env = SwarmEnv(SMALL, num_envs=4, seed=0)
    obs = env.reset()
    for _ in range(SMALL.horizon):
        obs, _, _, info = env.step(greedy_actions(obs))
    ep = info["episode"]
    assert bool((ep["tcr"] >= 0).all() and (ep["tcr"] <= 100).all())
    assert float(ep["acr"].sum()) > 0


def test_reward_completion_and_expiry_terms():
    """Completion pays w_comp*(1 + margin); every expiry costs w_exp to each agent nearby."""
    cfg = SMALL.replace(w_dist=0.0)
    env = SwarmEnv(cfg, num_envs=1, seed=2, record_events=True)
    obs = env.reset()
    for _ in range(cfg.horizon):
        obs, reward, _, _ = env.step(greedy_actions(obs))
        t = env.t
        want = torch.zeros(cfg.num_agents)
        for v in env.events:
            if v.get("t") != t or v["kind"] == "targets":
                continue
            if v["kind"] == "complete":
                start = next(
                    s for s in env.events if s["kind"] == "start" and s["task"] == v["task"]
                )
                want[v["agent"]] += 1 + (v["deadline"] - start["t"]) / v["service"]
            elif v["kind"] == "expire":
                p = env.tasks.pos[0, v["task"]]
                near = torch.linalg.vector_norm(env.pos[0] - p, dim=-1) <= cfg.obs_radius
                want -= cfg.w_exp * near.float()
        assert torch.allclose(reward[0], want, atol=1e-4)


def test_mean_ci():
    m, h, n = mean_ci([1.0, 2.0, 3.0, float("nan")])
    assert (m, n) == (2.0, 3) and h == pytest.approx(4.302652729911275 / math.sqrt(3))
    assert summarize({"x": [5.0]})["x"]["n"] == 1

"""stagrl-match: the slot-to-column map on a hand-checked case, the untrained (or
unweighted) scorer playing match-cover's episodes, and the learned pair costs against a
slow loop that adds each slot's residual to its pair by task id."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.evaluate import run_episodes
from stagrl.models.stgga_scorer import make_scorer
from stagrl.policies import POLICIES, make_policy
from stagrl.policies.hungarian import assign_batch
from stagrl.policies.match_learned import LearnedMatchPolicy, slot_columns
from stagrl.policies.matching import match_costs

SMALL = ScenarioConfig(num_agents=8, horizon=60, arrival_rate=0.8)


def _random_scorer(seed: int = 0):
    torch.manual_seed(seed)
    scorer = make_scorer(None, SMALL)
    with torch.no_grad():
        torch.nn.init.normal_(scorer.edge_head[-1].weight, std=2.0)
    return scorer


def test_slot_columns_by_task_id() -> None:
    obs = {
        "task_id": torch.tensor([[[7, 3, -1], [9, -1, -1]], [[4, -1, -1], [-1, -1, -1]]]),
        "global_task_id": torch.tensor([[3, 5, 7, -1], [4, 8, -1, -1]]),
    }
    cols = slot_columns(obs)  # task 9 is not in env 0's list (e.g. served): no column
    assert cols.tolist() == [[[2, 0, -1], [-1, -1, -1]], [[0, -1, -1], [-1, -1, -1]]]


def test_registered_as_a_learned_centralised_allocator() -> None:
    cls = POLICIES["stagrl-match"]
    assert cls is LearnedMatchPolicy and cls.mode == "global" and cls.learned
    with pytest.raises(ValueError, match="scale"):
        LearnedMatchPolicy(SMALL, scorer=make_scorer(None, SMALL), scale=-1.0)


def test_zero_residual_plays_match_cover() -> None:
    base = run_episodes(make_policy("match-cover", SMALL), SMALL, 3, 40, num_envs=3, progress=False)
    for policy in (
        LearnedMatchPolicy(SMALL, scorer=make_scorer(None, SMALL), compare=True),  # untrained
        LearnedMatchPolicy(SMALL, scorer=_random_scorer(), scale=0.0),
    ):
        mine = run_episodes(policy, SMALL, 3, 40, num_envs=3, progress=False)
        for key, value in base.items():
            assert np.array_equal(value, mine[key], equal_nan=True), key
    assert policy.residual.numel() and bool((policy.residual != 0).any())


def test_learned_costs_match_a_slow_loop() -> None:
    policy = LearnedMatchPolicy(SMALL, scorer=_random_scorer(), scale=0.7, compare=True)
    env = SwarmEnv(policy.env_config(SMALL), num_envs=2)
    obs = env.reset(seeds=[21, 22])
    policy.reset(2, [21, 22])
    checked = 0
    for _ in range(SMALL.horizon):
        out = policy.act(obs)
        # rebuild this step's learned costs slowly, from the residual the policy scored
        cost, _free, _busy = match_costs(obs, SMALL, policy.last_left, reach=None)
        ids, gid = obs["task_id"].numpy(), obs["global_task_id"].numpy()
        f = policy.residual.numpy()
        e, n, k = ids.shape
        for b in range(e):
            for i in range(n):
                for s in range(k):
                    if f[b, i, s] != 0:
                        (col,) = np.flatnonzero(gid[b] == ids[b, i, s])
                        cost[b, i, col] -= 0.7 * f[b, i, s]
                        checked += 1
        assert np.array_equal(assign_batch(cost), policy.pick)
        obs, _reward, done, _info = env.step_global(*out)
        if bool(done.all()):
            break
    assert checked > 100 and policy.departures > 0 and policy.choices > policy.departures

"""CBAA/CBBA: consensus vs the sequential greedy auction, communication and conflicts,
the env-level bids, option validation, registry and CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stagrl import cli
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments import evaluate
from stagrl.policies import POLICIES, apply, make_policy
from stagrl.policies.cbba import KEEP_BID, CBBAPolicy, cbaa
from stagrl.policies.hungarian import travel_time


def sequential_greedy(bids: np.ndarray) -> list[int]:
    """The sequential greedy auction (SGA) that CBAA converges to (Choi et al., 2009, for a
    connected graph and a score that does not depend on the other assignments): repeatedly
    take the best remaining (bid, -agent index) pair over agents without a task and
    unassigned tasks, assign it, remove its row and column. Held tasks (bid >= KEEP_BID)
    are assigned first, the lower agent index winning a shared one."""
    n, a = bids.shape
    held = [-1] * n
    free_rows, free_cols = set(range(n)), set(range(a))
    while True:
        pairs = [
            (bids[i, j], -i, j) for i in free_rows for j in free_cols if np.isfinite(bids[i, j])
        ]
        if not pairs:
            return held
        _, neg_i, j = max(pairs)
        held[-neg_i] = j
        free_rows.discard(-neg_i)
        free_cols.discard(j)
        if bids[-neg_i, j] >= KEEP_BID:  # the other holders of j lose it and bid on nothing
            free_rows -= {i for i in free_rows if bids[i, j] >= KEEP_BID}


def random_bids(rng: np.random.Generator, n: int, a: int, keep: bool) -> np.ndarray:
    """Bids with ties across agents on a task (small integer range) but none within a row,
    some tasks not biddable; with ``keep`` some agents hold a task and bid on nothing else."""
    bids = np.full((n, a), -np.inf)
    for i in range(n):
        bids[i] = -rng.choice(a + 2, size=a, replace=False).astype(float)
    bids[rng.random((n, a)) < 0.3] = -np.inf
    if keep:
        for i in np.flatnonzero(rng.random(n) < 0.3):
            bids[i] = -np.inf
            bids[i, rng.integers(a)] = KEEP_BID
    return bids


def path_graph(n: int) -> torch.Tensor:
    idx = torch.arange(n)
    return ((idx[:, None] - idx[None, :]).abs() <= 1).unsqueeze(0)  # [1, N, N]


@pytest.mark.parametrize("graph", ["complete", "path"])
@pytest.mark.parametrize("keep", [False, True])
def test_cbaa_converges_to_sequential_greedy_auction(graph, keep):
    rng = np.random.default_rng(5)
    for _ in range(150):
        n, a = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        bids = random_bids(rng, n, a, keep)
        adj = torch.ones(1, n, n, dtype=torch.bool) if graph == "complete" else path_graph(n)
        held, used = cbaa(torch.tensor(bids[None], dtype=torch.float32), adj, rounds=n * n + 1)
        assert used <= n * n, "did not converge"
        assert held[0].tolist() == sequential_greedy(bids), bids


def test_cbaa_batches_independently():
    rng = np.random.default_rng(9)
    bids = np.stack([random_bids(rng, 4, 5, keep=True) for _ in range(6)])  # [E, N, A]
    adj = torch.rand(6, 4, 4, generator=torch.Generator().manual_seed(1)) < 0.5
    batch, _ = cbaa(torch.tensor(bids), adj, rounds=3)
    for e in range(6):
        alone, _ = cbaa(torch.tensor(bids[e : e + 1]), adj[e : e + 1], rounds=3)
        assert torch.equal(batch[e], alone[0])


def test_no_communication_means_everyone_takes_its_own_best():
    # all three agents rank task 0 first: alone, each believes it wins it
    bids = torch.tensor([[[-1.0, -2.0, -3.0], [-1.5, -2.0, -2.5], [-1.2, -4.0, -5.0]]])
    alone, _ = cbaa(bids, torch.zeros(1, 3, 3, dtype=torch.bool), rounds=10)
    assert alone.tolist() == [[0, 0, 0]]
    full, _ = cbaa(bids, torch.ones(1, 3, 3, dtype=torch.bool), rounds=10)
    assert full.tolist() == [[0, 1, 2]]  # agent 1 outbids 2 on task 1 (-2.0 > -4.0)
    # too few rounds: agents 1 and 2 learn in round 1 that they lost task 0 and both bid
    # again; with one round they are left holding nothing
    short, used = cbaa(bids, torch.ones(1, 3, 3, dtype=torch.bool), rounds=1)
    assert (short.tolist(), used) == ([[0, -1, -1]], 1)


# ----------------------------------------------------------------- the env's bids
TINY = ScenarioConfig(
    num_agents=3,
    arrival_rate=0.3,
    world_size=300.0,
    obs_radius=500.0,
    service_min=2.0,
    service_max=6.0,
    horizon=80,
)


def test_env_assignment_is_the_sequential_greedy_auction_on_arrival_times():
    """Everything is within R_obs and comm range: at each step where several free agents
    see several tasks, the actions are the SGA over -travel_time (feasible pairs only),
    computed here from positions and the global task list."""
    env = SwarmEnv(TINY, num_envs=1, seed=2)
    policy = CBBAPolicy(TINY)
    obs = env.reset()
    time_scale = max(TINY.deadline_max, TINY.service_max)
    checked = 0
    for _ in range(TINY.horizon):
        free = obs["free"][0].numpy()
        gid = obs["global_task_id"][0].numpy()
        feats = obs["global_tasks"][0].numpy()
        open_cols = np.flatnonzero(obs["global_task_mask"][0].numpy() & (feats[:, 5] == 0))
        pos = obs["agent"][0, :, :2].numpy() * TINY.world_size
        dist = np.linalg.norm(pos[:, None] - feats[None, open_cols, :2] * TINY.world_size, axis=-1)
        arrival = travel_time(dist, TINY.v_max, TINY.a_max)
        feasible = arrival <= feats[None, open_cols, 3] * time_scale
        bids = np.where(free[:, None] & feasible, -arrival, -np.inf)  # [N, open]
        # columns travelling agents hold are not for sale
        for i in np.flatnonzero(~free & ~obs["in_service"][0].numpy()):
            bids[:, open_cols == int(obs["global_target"][0, i])] = -np.inf
        actions = policy.act(obs)
        expected = sequential_greedy(bids)
        ids = obs["task_id"][0].numpy()
        for i in np.flatnonzero(free):
            act = int(actions[0, i])
            got = -1 if act == 0 else int(ids[i, act - 1])
            want = -1 if expected[i] < 0 else int(gid[open_cols[expected[i]]])
            assert got == want, (i, actions, expected)
        # contested: two free agents would pick the same task on their own
        own_best = [int(np.argmax(row)) for row in bids if np.isfinite(row).any()]
        checked += len(own_best) > len(set(own_best))
        obs, _, done, _ = env.step(actions)
        if bool(done.all()):
            break
    assert checked >= 3  # the instance does exercise contested auctions


BIG = ScenarioConfig()  # R_obs = 400 m, v_max = 25 m/s, a_max = 5 m/s^2


def local_obs(agents, tasks) -> dict[str, torch.Tensor]:
    """One-env observation of free agents at ``agents [(x, y)]`` (m) that all observe all
    tasks ``[(x, y, tau_rem)]`` (nearest first, ids = list index); the keys CBBA reads."""
    n, k = len(agents), len(tasks)
    time_scale = max(BIG.deadline_max, BIG.service_max)
    pos = torch.tensor(agents, dtype=torch.float32)  # [N, 2]
    task_pos = torch.tensor([t[:2] for t in tasks], dtype=torch.float32)  # [K, 2]
    dist = torch.cdist(pos, task_pos)  # [N, K]
    order = torch.argsort(dist, dim=1, stable=True)  # [N, K] slot -> task
    feats = torch.zeros(k, 5)
    feats[:, 3] = torch.tensor([t[2] for t in tasks]) / time_scale
    agent = torch.zeros(1, n, 6)
    agent[0, :, :2] = pos / BIG.world_size
    edges = torch.zeros(1, n, k, 3)
    edges[0, ..., 2] = dist.gather(1, order) / BIG.obs_radius
    return {
        "agent": agent,
        "tasks": feats[order].unsqueeze(0),
        "edges": edges,
        "task_mask": torch.ones(1, n, k, dtype=torch.bool),
        "task_id": order.unsqueeze(0),
        "free": torch.ones(1, n, dtype=torch.bool),
        "target": torch.full((1, n), -1),
        "in_service": torch.zeros(1, n, dtype=torch.bool),
        "global_task_id": torch.arange(k).unsqueeze(0),
        "global_target": torch.full((1, n), -1),
    }


def test_tasks_that_cannot_be_reached_in_time_are_not_biddable():
    # nearest task: 100 m -> 100/25 + 25/5 = 9 s needed; the other: 300 m, 60 s left
    policy = CBBAPolicy(BIG)
    late = local_obs([(1000, 1000)], [(1100, 1000, 8.5), (1300, 1000, 60.0)])
    assert policy.act(late).tolist() == [[2]]
    in_time = local_obs([(1000, 1000)], [(1100, 1000, 9.5), (1300, 1000, 60.0)])
    assert policy.act(in_time).tolist() == [[1]]
    nothing = local_obs([(1000, 1000)], [(1100, 1000, 8.5), (1300, 1000, 16.0)])
    assert policy.act(nothing).tolist() == [[0]]


def test_nearer_agent_wins_and_the_other_takes_its_next_task():
    # both agents' nearest task is task 0; agent 1 is nearer to it, so agent 0 takes task 1
    obs = local_obs([(1000, 1000), (1120, 1000)], [(1100, 1000, 60.0), (750, 1000, 60.0)])
    assert obs["task_id"][0].tolist() == [[0, 1], [0, 1]]
    assert CBBAPolicy(BIG).act(obs).tolist() == [[2, 1]]
    # out of communication range both go for task 0: a conflict
    assert CBBAPolicy(BIG, comm_radius=100.0).act(obs).tolist() == [[1, 1]]


# ----------------------------------------------------------------- rollouts and ACR
CONFLICT = ScenarioConfig(num_agents=8, arrival_rate=0.4, world_size=1200.0, horizon=80)


def rollout_acr(**options) -> float:
    env = SwarmEnv(CONFLICT, num_envs=3, seed=11)
    policy = make_policy("cbba", CONFLICT, **options)
    obs = env.reset()
    policy.reset(3)
    done = torch.zeros(3, dtype=torch.bool)
    while not bool(done.all()):
        obs, _, done, info = apply(env, policy, obs)
    return float(info["episode"]["acr"].mean())


def test_communication_removes_conflicts():
    assert rollout_acr(comm_radius=1e-3) > 0.0  # no one hears anyone: conflicts
    assert rollout_acr(comm_radius=1e5, rounds=50) == 0.0  # everyone hears everyone
    # 2 R_obs: any two agents that see one task are neighbours, and two neighbours never
    # both keep a task after a consensus step, however few the rounds
    assert rollout_acr() == 0.0
    assert rollout_acr(rounds=1) == 0.0
    assert rollout_acr(comm_radius=CONFLICT.obs_radius / 2) > 0.0


# ----------------------------------------------------------------- options, registry, CLI
@pytest.mark.parametrize(
    "options, field",
    [
        ({"comm_radius": -1.0}, "comm_radius"),
        ({"comm_radius": 0}, "comm_radius"),
        ({"comm_radius": "far"}, "comm_radius"),
        ({"rounds": 0}, "rounds"),
        ({"rounds": 2.5}, "rounds"),
        ({"rounds": True}, "rounds"),
        ({"bundle_length": 0}, "bundle_length"),
        ({"bundle_length": 2}, "bundle_length"),
    ],
)
def test_bad_options(options, field):
    with pytest.raises(ValueError, match=field) as exc:
        make_policy("cbba", TINY, **options)
    assert "\n" not in str(exc.value)


def test_registry_and_defaults():
    assert POLICIES["cbba"] is CBBAPolicy
    policy = make_policy("cbba", TINY)
    assert policy.mode == "local"
    assert (policy.comm_radius, policy.rounds, policy.bundle_length) == (1000.0, 10, 1)


def test_cli_evaluate(capsys):
    argv = ["evaluate", "--policy", "cbba", "--episodes", "2", "--agents", "5"]
    assert cli.main([*argv, "--set", "horizon=30", "--no-progress"]) == 0
    assert "cbba" in capsys.readouterr().out


def test_cli_bad_cbba_option_is_one_line_exit_2(capsys, monkeypatch):
    def bad_make_policy(name, config, **kwargs):
        return make_policy(name, config, comm_radius=-1, **kwargs)

    # the CLI has no cbba options: build the policy with a bad one where evaluate builds it
    monkeypatch.setattr(evaluate, "make_policy", bad_make_policy)
    argv = ["evaluate", "--policy", "cbba", "--episodes", "2", "--agents", "5", "--no-progress"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "comm_radius" in err


def test_columns_nobody_bids_on_change_nothing():
    rng = np.random.default_rng(3)
    bids = torch.tensor(np.stack([random_bids(rng, 4, 4, keep=True) for _ in range(5)]))
    held, _ = cbaa(bids, torch.ones(5, 4, 4, dtype=torch.bool), rounds=20)
    # interleave empty columns: [empty, c0, empty, c1, ...]
    padded = torch.full((5, 4, 8), -torch.inf, dtype=bids.dtype)
    padded[..., 1::2] = bids
    held_padded, _ = cbaa(padded, torch.ones(5, 4, 4, dtype=torch.bool), rounds=20)
    assert torch.equal(held_padded, torch.where(held >= 0, 2 * held + 1, -1))

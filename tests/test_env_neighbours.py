"""The grid kernels (``env/_neighbours.py``) give the episodes of the all-pairs kernels
they replaced, to the bit, and the neighbour lists of an all-pairs test on hard layouts."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
import torch

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.env import observation as ob
from stagrl.policies import apply, make_policy

pytest.importorskip("numba")


def scaled(n: int, **changes) -> ScenarioConfig:
    """The scaled scenario of N agents (the ``scaled-n*`` presets), 150 steps."""
    return ScenarioConfig(
        num_agents=n,
        arrival_rate=round(0.6 * n / 30, 6),
        world_size=float(round(2000 * math.sqrt(n / 30))),
        horizon=150,
        **changes,
    )


def digest(config: ScenarioConfig, policy_name: str, seed: int, num_envs: int) -> str:
    """sha256 (16 hex digits) of every observation, reward and info tensor of one batch."""
    h = hashlib.sha256()
    env = SwarmEnv(config, num_envs=num_envs, seed=seed)
    policy = make_policy(policy_name, config)
    with torch.inference_mode():
        obs = env.reset()
        policy.reset(num_envs)
        for _ in range(config.horizon):
            for key in sorted(obs):
                t = obs[key].contiguous()
                h.update(f"{key}{tuple(t.shape)}".encode())
                h.update(t.numpy().tobytes())
            obs, reward, _done, info = apply(env, policy, obs)
            h.update(reward.contiguous().numpy().tobytes())
            for key in sorted(info):
                if isinstance(info[key], torch.Tensor):
                    h.update(key.encode())
                    h.update(info[key].contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


RELAY1 = {"relay_hops": 1, "relay_claims": True}
RELAY2 = {"relay_hops": 2, "relay_claims": True}
# digests recorded with the all-pairs kernels (distances to every task and agent, then
# insertion sorts; the [E, N, N] reach of relayed claims), seed 7, E = 2, 150 steps
GOLDEN = [
    (30, {}, "least-cost-reach", "8de02a53e18d4b2c"),
    (30, {}, "greedy", "1c9beb4ac3686292"),
    (30, {**RELAY1, "service_intent": True}, "least-cost-reach", "94a86e2832624b3e"),
    (30, RELAY2, "least-cost-reach", "e17d9ad76e14e81e"),
    (30, RELAY2, "greedy", "28d28c2f07bd3fab"),
    (100, {}, "least-cost-reach", "1bf8770a75a45252"),
    (100, RELAY1, "least-cost-reach", "e02186e0e0039e59"),
    (100, RELAY2, "greedy", "00887c0f34b39c76"),
    (300, {}, "least-cost-reach", "d639966b71df7892"),
    (300, RELAY1, "least-cost-reach", "46889c18708766a7"),
]


@pytest.mark.parametrize(("n", "changes", "policy", "want"), GOLDEN)
def test_episodes_equal_the_all_pairs_kernels(n, changes, policy, want):
    assert digest(scaled(n, **changes), policy, seed=7, num_envs=2) == want


def layouts() -> list[tuple[torch.Tensor, torch.Tensor, float]]:
    """(agent positions [E, N, 2], task positions [E, U, 2], world side): integer grids
    with pairs at exactly 300-400-500 m (ties and points on a radius), duplicates, agents
    far outside the tasks' bounds, and a sparse world far wider than the grid may be."""
    gen = torch.Generator().manual_seed(11)
    out = []
    # small sets (every pair), grids of 8-10 cells a side, a sparse world whose grid is
    # capped (wide cells), and a crowd (more neighbours than the buffers first hold)
    sizes = ((7, 5, 1500.0), (40, 60, 2500.0), (150, 200, 4000.0), (100, 80, 1e6), (90, 20, 700.0))
    for n, u, world in sizes:
        pos = torch.round(torch.rand(3, n, 2, generator=gen) * world / 100) * 100
        tasks = torch.round(torch.rand(3, u, 2, generator=gen) * world / 100) * 100
        pos[:, 1] = pos[:, 0] + torch.tensor([300.0, 400.0])  # 500 m apart
        pos[:, 2] = pos[:, 0]  # the same place
        tasks[:, 1] = pos[:, 0] + torch.tensor([240.0, 320.0])  # 400 m from agent 0
        tasks[:, 2] = tasks[:, 1]  # two tasks at the same place
        pos[:, 3] = torch.tensor([-5000.0, 3 * world])  # outside everything
        out.append((pos, tasks, world))
    return out


def brute_neighbours(pos: np.ndarray, r2: float) -> list[list[tuple[int, float]]]:
    """Per (e, i): sorted (j, float32 squared distance) with j != i within r2."""
    rows = []
    for e in range(pos.shape[0]):
        for i in range(pos.shape[1]):
            d = pos[e, i] - pos[e]  # float32
            d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
            rows.append([(j, float(d2[j])) for j in range(pos.shape[1]) if j != i and d2[j] <= r2])
    return rows


def test_comm_graph_lists_the_all_pairs_neighbours():
    for pos, _tasks, _world in layouts():
        start, nbr, nbr_d2 = ob.comm_graph(pos, 500.0, "numba")
        want = brute_neighbours(pos.numpy(), 500.0 * 500.0)
        e_n, n_n = pos.shape[:2]
        got = []
        for e in range(e_n):
            for i in range(n_n):
                a, b = start[e, i], start[e, i + 1]
                got.append(sorted(zip(nbr[a:b].tolist(), nbr_d2[a:b].tolist(), strict=True)))
        assert got == want
        assert any((1, 250000.0) in row for row in got)  # the pair on the radius


def graph_inputs(pos: torch.Tensor, tasks: torch.Tensor):
    """``local_graphs`` inputs for unserved tasks at ``tasks`` (every column valid)."""
    e, u = tasks.shape[:2]
    gen = torch.Generator().manual_seed(5)
    gfeat = torch.rand(e, u + 1, ob.GLOBAL_TASK_FEATURES, generator=gen)
    gfeat[:, u] = 0.0
    gpos = torch.cat([tasks, torch.zeros(e, 1, 2)], 1)
    gid = torch.cat([torch.arange(u).expand(e, u), torch.full((e, 1), -1)], 1)
    ucol = torch.arange(u).expand(e, u).contiguous()
    return pos, tasks, torch.ones(e, u, dtype=torch.bool), ucol, gfeat, gpos, gid


def brute_lists(pos: np.ndarray, tasks: np.ndarray, hops: int) -> list[list[tuple[int, bool]]]:
    """Per (e, i): (column, relayed) of its star graph by all-pairs float32 tests: the own
    tasks within 400 m by (squared distance, column), then those of the agents within
    ``hops`` hops of the 500 m comm graph that i lacks, in the same order."""
    e_n, n_n = pos.shape[:2]
    rows = []
    for e in range(e_n):
        d = pos[e, :, None] - tasks[e, None]  # [N, U, 2] float32
        d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
        own = [{u for u in range(tasks.shape[1]) if d2[i, u] <= 400.0 * 400.0} for i in range(n_n)]
        links = brute_neighbours(pos[e : e + 1], 500.0 * 500.0)
        for i in range(n_n):
            reached, frontier = {i}, {i}
            for _ in range(hops):
                frontier = {j for a in frontier for j, _d in links[a]} - reached
                reached |= frontier
            relay = set().union(*(own[j] for j in reached - {i})) - own[i] if hops else set()
            mine = sorted(own[i], key=lambda u: (d2[i, u], u))
            rows.append(
                [(u, False) for u in mine]
                + [(u, True) for u in sorted(relay, key=lambda u: (d2[i, u], u))]
            )
    return rows


@pytest.mark.parametrize("hops", [0, 1, 2])
@pytest.mark.parametrize("width", [1, 16])  # 1: the list buffers grow while building
def test_local_graphs_equal_all_pairs_lists(hops, width, monkeypatch):
    """The slots (ids, relayed flags, counts) equal an all-pairs reference, ties by column;
    the features equal the torch backend's wherever it orders the same (no ties)."""
    monkeypatch.setitem(ob._LIST_WIDTH, "width", width)
    most, n_relayed = 0, 0
    for pos, tasks, _world in layouts():
        args = (*graph_inputs(pos, tasks), 400.0, None)
        feat, edges, mask, lid, relayed, counts = ob.local_graphs(*args, "numba", 500.0, hops)
        want = brute_lists(pos.numpy(), tasks.numpy(), hops)
        got = []
        for e in range(pos.shape[0]):
            for i in range(pos.shape[1]):
                c = int(counts[e, i])
                assert bool(mask[e, i, :c].all()) and not bool(mask[e, i, c:].any())
                row = zip(lid[e, i, :c].tolist(), relayed[e, i, :c].tolist(), strict=True)
                got.append(list(row))
        assert got == want
        most, n_relayed = max(most, int(counts.max())), n_relayed + int(relayed.sum())
        ref = ob.local_graphs(*args, "torch", 500.0, hops)
        same = (lid == ref[3]).all(-1)  # [E, N] rows the torch top-k orders the same
        assert bool(same.any())
        assert torch.equal(feat[same], ref[0][same])
        torch.testing.assert_close(edges[same], ref[1][same], atol=1e-5, rtol=1e-5)
    assert most > 1 and (hops == 0 or n_relayed > 0)  # width 1 grew; relay exercised


def test_claims_equal_the_torch_reference_on_hard_layouts():
    """Claims and relayed claims (2 hops, so a 3-hop search) on the same layouts, some
    agents flying to tasks, against the torch form's all-pairs tensors."""
    gen = torch.Generator().manual_seed(8)
    for pos, tasks, _world in layouts():
        e, n = pos.shape[:2]
        args = (*graph_inputs(pos, tasks), 400.0, None)
        _f, edges, _m, lid, relayed, _c = ob.local_graphs(*args, "numba", 500.0, 2)
        u = tasks.shape[1]
        target = torch.where(torch.rand(e, n, generator=gen) < 0.5, -1, 0)
        target = torch.where(target >= 0, torch.randint(0, u, (e, n), generator=gen), -1)
        tdist = pos - tasks.gather(1, target.clamp_min(0).unsqueeze(-1).expand(-1, -1, 2))
        tdist = tdist.norm(dim=-1)
        who = (pos, target, tdist, lid, tasks, edges[..., 2] * 400.0)
        got = {}
        for backend in ("numba", "torch"):
            claim = ob.claims(*who, 500.0, 400.0, u, backend)
            got[backend] = ob.relayed_claims(claim, relayed, *who, 500.0, 400.0, 2, u, backend)
        a, b = got["numba"], got["torch"]
        assert torch.equal(a[..., [0, 2]], b[..., [0, 2]])
        torch.testing.assert_close(a[..., 1], b[..., 1], atol=1e-6, rtol=0)

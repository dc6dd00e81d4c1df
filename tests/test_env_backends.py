"""The compiled kernels and the torch reference give the same simulation."""

import dataclasses

import pytest
import torch
from conftest import SMALL, random_actions
from torch.testing import assert_close

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.env import observation as ob
from stagrl.env import tasks as lifecycle
from stagrl.env.dynamics import integrate

pytest.importorskip("numba")


def test_compact_backends_agree():
    gen = torch.Generator().manual_seed(0)
    for shape in [(5, 17), (1, 1), (3, 0), (4, 40)]:
        mask = torch.rand(shape, generator=gen) < 0.3
        a = ob.compact(mask, "numba")
        b = ob.compact(mask, "torch")
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_integrate_backends_agree():
    gen = torch.Generator().manual_seed(1)
    pos = torch.rand(64, 2, generator=gen) * 2000
    vel = (torch.rand(64, 2, generator=gen) - 0.5) * 40
    goal = torch.rand(64, 2, generator=gen) * 2000
    goal[:8] = pos[:8] + vel[:8] * 0.5  # on the path: these arrive this step
    for _ in range(30):
        a = integrate(pos, vel, goal, 25.0, 5.0, 1.0, 5.0, 2000.0, backend="numba")
        b = integrate(pos, vel, goal, 25.0, 5.0, 1.0, 5.0, 2000.0, backend="torch")
        assert torch.equal(a[2], b[2])
        assert torch.allclose(a[0], b[0], atol=1e-3) and torch.allclose(a[1], b[1], atol=1e-4)
        pos, vel = b[0], b[1]


def test_reach_backends_agree():
    """The comm-graph reach (relay_hops) of the search kernel equals the matrix powers,
    with pairs exactly at comm_radius included."""
    gen = torch.Generator().manual_seed(3)
    for n in (12, 70):  # one and two 64-bit words per row
        pos = torch.round(torch.rand(6, n, 2, generator=gen) * 1500 * (n / 12) ** 0.5)
        pos[:, 1] = pos[:, 0] + torch.tensor([300.0, 400.0])  # exactly 500 m apart
        for hops in (1, 2, 3):
            a = ob._reach(pos, 500.0, hops, "numba")
            b = ob._reach(pos, 500.0, hops, "torch")
            assert torch.equal(a, b) and bool(a[:, 0, 1].all())
            assert not bool(a.diagonal(dim1=1, dim2=2).any())
            assert 0 < int(a.sum()) < a.numel() - 6 * n  # neither empty nor complete


RELAYED = SMALL.replace(relay_hops=2, relay_claims=True, world_size=1200.0)


@pytest.mark.parametrize("cfg", [SMALL, SMALL.replace(max_obs_tasks=2, obs_radius=900.0), RELAYED])
def test_whole_episodes_agree(cfg: ScenarioConfig):
    envs = {b: SwarmEnv(cfg, num_envs=3, seed=4, backend=b) for b in ("numba", "torch")}
    obs = {b: env.reset() for b, env in envs.items()}
    gen = torch.Generator().manual_seed(2)
    relayed = 0
    for _ in range(cfg.horizon):
        act = random_actions(obs["torch"], gen)
        out = {b: env.step(act) for b, env in envs.items()}
        obs = {b: o[0] for b, o in out.items()}
        for key in ("task_mask", "task_id", "action_mask", "free", "target", "global_task_id"):
            assert torch.equal(obs["numba"][key], obs["torch"][key]), key
        for key in ("agent", "tasks", "edges", "claims", "global_tasks"):
            assert torch.allclose(obs["numba"][key], obs["torch"][key], atol=1e-5), key
        assert torch.allclose(out["numba"][1], out["torch"][1], atol=1e-4)
        assert torch.equal(
            out["numba"][3]["dropped_obs_tasks"], out["torch"][3]["dropped_obs_tasks"]
        )
        if cfg.relay_claims:
            relayed += int(obs["torch"]["relayed"].sum())
    assert relayed > 0 or not cfg.relay_claims  # the relayed-intent kernel was exercised


@pytest.mark.parametrize(
    "cfg",
    [
        SMALL.replace(arrival_rate=1.0, world_size=800.0),  # crowded: conflicts and expiries
        SMALL.replace(ground_when_empty=True, energy_capacity=3000.0),  # grounded agents
    ],
)
def test_task_lifecycle_backends_agree_to_the_bit(cfg: ScenarioConfig, monkeypatch):
    """Every step of an episode, the lifecycle kernel and the torch stages get the same
    inputs and must give the same task table, targets, masks and times, bit for bit."""
    seen = {"starts": 0, "done": 0, "expired": 0, "shared": 0}
    real = lifecycle.advance_tasks

    def both(target, in_service, arrived, status, start, end, server, table, t, t_new, backend):
        state = (status, start, end, server)
        ref = [x.clone() for x in state]
        got = real(target, in_service, arrived, *state, table, t, t_new, "numba")
        want = real(target, in_service, arrived, *ref, table, t, t_new, "torch")
        for a, b in zip(state, ref, strict=True):
            assert torch.equal(a.nan_to_num(-7.0), b.nan_to_num(-7.0))
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
        for f in dataclasses.fields(lifecycle.StepTasks):
            a, b = getattr(got[2], f.name), getattr(want[2], f.name)
            assert torch.equal(a.nan_to_num(-7.0), b.nan_to_num(-7.0)), f.name
        for key, field in (("starts", "starts"), ("done", "done"), ("expired", "expired")):
            seen[key] += int(getattr(want[2], field).sum())
        seen["shared"] += int(want[2].num_shared.sum())
        return got

    monkeypatch.setattr(lifecycle, "advance_tasks", both)
    env = SwarmEnv(cfg, num_envs=4, seed=3, backend="numba")
    obs, gen = env.reset(), torch.Generator().manual_seed(5)
    for _ in range(cfg.horizon):
        obs = env.step(random_actions(obs, gen))[0]
    assert all(v > 0 for v in seen.values()), seen  # every branch was exercised


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend"):
        SwarmEnv(SMALL, backend="cuda")


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_claims_hand_made(backend: str):
    """Agent 0 (free) sees tasks 5 at (250, 0) and 7 at (0, 300); agent 1 (300 m away)
    flies to task 5 and is 50 m from it, agent 2 (1 km away, beyond comm_radius) flies to
    task 7: for agent 0 only task 5 is claimed, and no free agent is nearer to either."""
    if backend == "numba" and ob._kernels is None:
        pytest.skip("numba not installed")
    pos = torch.tensor([[[0.0, 0.0], [300.0, 0.0], [1000.0, 0.0]]])
    target = torch.tensor([[-1, 5, 7]])
    target_dist = torch.tensor([[0.0, 50.0, 10.0]])
    task_pos = torch.zeros(1, 9, 2)
    task_pos[0, 5], task_pos[0, 7] = torch.tensor([250.0, 0.0]), torch.tensor([0.0, 300.0])

    def run(task_id):
        slot_pos = task_pos[0, task_id.clamp_min(0)]  # [1, N, K, 2]
        slot_dist = (pos.unsqueeze(2) - slot_pos).norm(dim=-1) * (task_id >= 0)
        return ob.claims(
            pos, target, target_dist, task_id, task_pos, slot_dist, 800.0, 400.0, 9, backend
        )

    task_id = torch.tensor([[[5, 7, -1], [-1, -1, -1], [-1, -1, -1]]])
    expect = torch.zeros(1, 3, 3, 3)
    expect[0, 0, 0, :2] = torch.tensor([1.0, (250.0 - 50.0) / 400.0])
    torch.testing.assert_close(run(task_id), expect)
    # agent 1 never hears itself (task 5 is not "claimed" for it); it hears agent 2 (700 m)
    # fly to task 7 (lead (424 - 10) / 400 clipped to 1), and free agent 0 is nearer than
    # agent 1 to task 7 (300 m against 424 m)
    task_id[0, 1, :2] = torch.tensor([5, 7])
    out = run(task_id)
    assert out[0, 1, 0].tolist() == [0.0, 0.0, 0.0]
    assert out[0, 1, 1].tolist() == [1.0, 1.0, 1.0]


def test_global_list_backends_agree_bit_for_bit():
    """The global-list kernel reproduces the torch reference exactly (float32 arithmetic
    as torch's, also with a step and a world side that float32 cannot hold)."""
    cfg = SMALL.replace(dt=0.3, world_size=1155.3, arrival_rate=1.0)
    env = SwarmEnv(cfg, num_envs=4, seed=9, backend="torch")
    obs = env.reset()
    gen = torch.Generator().manual_seed(3)
    for _ in range(cfg.horizon):
        tk = env.tasks
        args = (env.status, tk.arrival, tk.deadline, tk.service, tk.pos, env.target, env.t,
                cfg.world_size, env.time_scale, 1)  # fmt: skip
        a, b = ob.global_list(*args, "numba"), ob.global_list(*args, "torch")
        width, u = a["gvalid"].shape[1], a["ucol"].shape[1]
        assert b["gvalid"].shape[1] == width and b["ucol"].shape[1] == u
        for key in ("gidx", "gvalid", "gid", "ucol", "uvalid", "gtarget", "gpos"):
            assert torch.equal(a[key], b[key]), key
        assert torch.equal(a["gfeat"], b["gfeat"])  # (padding: +0 against the reference's -0)
        valid = b["uvalid"].unsqueeze(-1)
        assert torch.equal(a["upos"] * valid, b["upos"] * valid)
        obs, *_ = env.step(random_actions(obs, gen))


def test_claims_kernel_equals_reference_on_episodes():
    """The claims kernel (free agents listed once per env, padding skipped) gives the
    torch reference's flags exactly on whole episodes, committed agents included (the
    lead to float32 rounding: the kernel divides in float64)."""
    env = SwarmEnv(SMALL.replace(num_agents=12, arrival_rate=0.8), num_envs=3, seed=6)
    obs = env.reset()
    gen = torch.Generator().manual_seed(4)
    for _ in range(100):
        tk = env.tasks
        tpos = env.task_positions(env.target.clamp_min(0))
        tdist = torch.linalg.vector_norm(env.pos - tpos, dim=-1)
        args = (env.pos, env.target, tdist, obs["task_id"], tk.pos,
                obs["edges"][..., 2] * SMALL.obs_radius, SMALL.comm_radius, SMALL.obs_radius,
                env.num_task_slots)  # fmt: skip
        a, b = ob.claims(*args, "numba"), ob.claims(*args, "torch")
        assert torch.equal(a[..., [0, 2]], b[..., [0, 2]])
        assert_close(a[..., 1], b[..., 1], atol=1e-6, rtol=0)
        obs, *_ = env.step(random_actions(obs, gen))

"""Availability-aware allocators: hungarian-eta's reservations, the rolling VRPTW planner,
greedy-eta and the optional ``service_intent`` observation (numba vs torch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.cli import main
from stagrl.env import KEEP, RELEASE
from stagrl.env import observation as ob
from stagrl.experiments.evaluate import run_episodes
from stagrl.policies import POLICIES, apply, default_policies, make_policy
from stagrl.policies.clairvoyant import plan_tasks
from stagrl.policies.eta import HungarianETAPolicy, ServiceClock
from stagrl.policies.hungarian import DeadlineHungarianPolicy

CFG = ScenarioConfig()  # L = 2000 m, v_max = 25 m/s, a_max = 5 m/s^2
TIME_SCALE = max(CFG.deadline_max, CFG.service_max)
SMALL = ScenarioConfig(num_agents=6, arrival_rate=0.3, horizon=120)


def make_obs(agents, tasks, busy, time):
    """One env: ``agents`` = [(x, y)] m; ``tasks`` = [(x, y, tau_req, tau_rem, served_by)]
    (served_by = agent index serving it, or -1); ``busy`` = in-service flags."""
    n, a = len(agents), len(tasks)
    agent = torch.zeros(1, n, 6)
    agent[0, :, :2] = torch.tensor(agents, dtype=torch.float32) / CFG.world_size
    agent[0, :, 5] = 1.0
    feats = torch.zeros(1, a, 6)
    target = torch.full((1, n), -1)
    for j, (x, y, req, rem, by) in enumerate(tasks):
        feats[0, j] = torch.tensor(
            [
                x / CFG.world_size,
                y / CFG.world_size,
                req / TIME_SCALE,
                rem / TIME_SCALE,
                rem / req,
                float(by >= 0),
            ]
        )
        if by >= 0:
            target[0, by] = j
    return {
        "agent": agent,
        "global_tasks": feats,
        "global_task_mask": torch.ones(1, a, dtype=torch.bool),
        "global_task_id": torch.arange(a).unsqueeze(0),
        "in_service": torch.tensor([busy]),
        "target": target,
        "global_target": target.clone(),  # task id = column here
        "time": torch.tensor([float(time)]),
    }


# B (agent 0) serves task S (tau_req 60 s) on its site from t = 0; T1 is 100 m from B;
# F (agent 1) is free, 1.5 km from T1 and 1.7 km from T2.
B, F = (300.0, 1900.0), (1900.0, 1900.0)
S, T1, T2 = (300.0, 1900.0), (400.0, 1900.0), (1900.0, 200.0)


def two_steps(policy, t1_rem: float, left: float = 8.0):
    """Obs at t = 0 (B starts serving S) then at 60 - left (B has `left` s to go)."""
    tasks = [(*S, 60.0, 50.0, 0), (*T1, 60.0, t1_rem, -1), (*T2, 60.0, 100.0, -1)]
    policy.act(make_obs([B, F], tasks, [True, False], 0.0))
    return policy.act(make_obs([B, F], tasks, [True, False], 60.0 - left))


def test_service_clock_reads_the_time_left_from_the_observations() -> None:
    clock = ServiceClock(CFG)
    tasks = [(*S, 60.0, 50.0, 0), (*T1, 60.0, 50.0, -1)]
    assert clock.update(make_obs([B, F], tasks, [True, False], 0.0)).tolist() == [[60, 0]]
    assert clock.update(make_obs([B, F], tasks, [True, False], 52.0)).tolist() == [[8, 0]]
    # a fresh clock that first sees B in service takes it to have just started
    fresh = ServiceClock(CFG)
    assert fresh.update(make_obs([B, F], tasks, [True, False], 52.0)).tolist() == [[60, 0]]


def test_busy_agent_about_to_finish_gets_the_task_and_the_free_one_goes_elsewhere() -> None:
    # B: 8 s + 100 m (9 s) = 17 s to start T1; F: 1500 m = 65 s. The matching reserves T1
    # for B and sends F to T2 (73 s); hungarian-dl, blind to B, sends F to T1.
    policy = HungarianETAPolicy(CFG)
    assert two_steps(policy, t1_rem=100.0).tolist() == [[KEEP, 2]]
    assert policy.reserved.tolist() == [[1, -1]]
    tasks = [(*S, 60.0, 50.0, 0), (*T1, 60.0, 100.0, -1), (*T2, 60.0, 100.0, -1)]
    dl = DeadlineHungarianPolicy(CFG).act(make_obs([B, F], tasks, [True, False], 52.0))
    assert dl.tolist() == [[KEEP, 1]]


def test_no_reservation_when_the_service_ends_too_late() -> None:
    # B needs 30 s + 9 s = 39 s for T1 but T1 has 26 s left: no reservation. F is 500 m
    # from T1 (20 + 5 = 25 s) and takes it.
    global F
    keep, F = F, (900.0, 1900.0)
    try:
        policy = HungarianETAPolicy(CFG)
        assert two_steps(policy, t1_rem=26.0, left=30.0).tolist() == [[KEEP, 1]]
        assert policy.reserved.tolist() == [[-1, -1]]
        # with time to spare B reserves it and F is sent to T2
        policy = HungarianETAPolicy(CFG)
        assert two_steps(policy, t1_rem=60.0, left=30.0).tolist() == [[KEEP, 2]]
        assert policy.reserved.tolist() == [[1, -1]]
    finally:
        F = keep


def test_no_busy_agent_no_difference_to_hungarian_dl() -> None:
    env = SwarmEnv(SMALL, num_envs=3, seed=5)
    obs = env.reset()
    eta, dl = make_policy("hungarian-eta", SMALL), make_policy("hungarian-dl", SMALL)
    eta.reset(3)
    while not bool(obs["in_service"].any()):
        a = eta.act(obs)
        assert torch.equal(a, dl.act(obs))
        obs, *_ = env.step_global(a)


def test_hungarian_eta_rollout_has_no_conflicts_and_reservations_happen() -> None:
    cfg = ScenarioConfig(num_agents=10, arrival_rate=0.6, horizon=150)
    env, policy = SwarmEnv(cfg, num_envs=3, seed=11), make_policy("hungarian-eta", cfg)
    obs, reserved = env.reset(), 0
    policy.reset(3)
    for _ in range(cfg.horizon):
        obs, _, done, info = apply(env, policy, obs)
        reserved += int((policy.reserved >= 0).sum())
    assert reserved > 0
    assert torch.equal(info["episode"]["acr"], torch.zeros(3, dtype=torch.float64))


# ----------------------------------------------------------------- rolling-vrptw
def test_plan_with_ready_times_leaves_a_busy_agent_out_of_an_early_window() -> None:
    home = np.array([[0.0, 0.0], [300.0, 0.0]])  # agent 0 on the task's site, agent 1 300 m
    pos, service = np.array([[0.0, 0.0]]), np.array([20.0])
    args = (np.array([0.0]), np.array([30.0]), service, SMALL)
    busy_late = plan_tasks(home, pos, args[0], args[1], service, SMALL, ready=np.array([40, 0]))
    assert busy_late.routes == [[], [0]]  # agent 0 is free only after the deadline
    busy_soon = plan_tasks(home, pos, *args[:2], service, SMALL, ready=np.array([5, 0]))
    assert busy_soon.routes == [[0], []]  # free in time, and 0 m away


def test_rolling_planner_never_uses_a_task_before_its_arrival() -> None:
    env = SwarmEnv(SMALL, num_envs=2, seed=21)
    policy = make_policy("rolling-vrptw", SMALL, replan=3)
    obs = env.reset()
    policy.reset(2, env.seeds)
    planned = 0
    for _ in range(SMALL.horizon):
        actions = policy.act(obs)
        for e in range(2):
            for route in policy.routes[e]:
                ids = torch.tensor(route, dtype=torch.long)
                assert bool((env.tasks.arrival[e, ids] <= env.t + 1e-6).all())
                planned += len(route)
        obs, _, done, info = env.step_global(actions)
    assert planned > 0
    assert policy.solver_stats()["solves"] == 2 * len(range(0, SMALL.horizon, 3))


def test_rolling_planner_is_deterministic_whatever_the_batch() -> None:
    cfg = SMALL.replace(num_agents=8, arrival_rate=0.5)
    runs = []
    for episodes, num_envs in ((3, 3), (3, 1)):
        policy = make_policy("rolling-vrptw", cfg)
        runs.append(run_episodes(policy, cfg, episodes, 1_000_000, num_envs, progress=False))
        assert policy.solver_stats()["hit_time_limit"] == 0  # else speed-dependent
    for key in ("tcr", "art", "acr", "completed", "expired"):
        np.testing.assert_array_equal(runs[0][key], runs[1][key])
    assert np.all(runs[0]["acr"] == 0)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"replan": 0}, "replan must be a positive integer, got 0"),
        ({"replan": 2.5}, "replan must be a positive integer, got 2.5"),
        ({"time_limit": 0}, "time_limit must be a positive number, got 0"),
        ({"metaheuristic": "TABU"}, "metaheuristic must be one of"),
    ],
)
def test_rolling_bad_options_are_one_line(options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as info:
        make_policy("rolling-vrptw", SMALL, **options)
    assert "\n" not in str(info.value)


# ----------------------------------------------------------------- service_intent / greedy-eta
@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_service_intent_hand_made(backend: str) -> None:
    """Agent 1 serves a task with 8 s left, 100 m from task 4; agent 0 (free) is 600 m
    from task 4 and 500 m from agent 1; agent 2 (free, 1 km from agent 1: beyond
    comm_radius of agent 0? no: 1.5 km from agent 0) sees task 4 too."""
    if backend == "numba" and ob._kernels is None:
        pytest.skip("numba not installed")
    pos = torch.tensor([[[0.0, 0.0], [500.0, 0.0], [1500.0, 0.0]]])
    busy = torch.tensor([[False, True, False]])
    left = torch.tensor([[0.0, 8.0, 0.0]])
    task_id = torch.tensor([[[4, -1], [4, -1], [4, -1]]])
    slot_dist = torch.tensor([[[600.0, 0.0], [100.0, 0.0], [900.0, 0.0]]])
    slot_rem = torch.full((1, 3, 2), 50.0)

    def run(rem):
        return ob.service_intent(
            pos, busy, left, task_id, slot_dist, rem, 800.0, 25.0, 5.0, 120.0, 9, backend
        )

    out = run(slot_rem)
    # agent 1's next task is 4 (8 + 100/25 + 5 = 17 s <= 50 s); agent 0 needs 29 s: sooner,
    # lead (29 - 17) / 120; agent 2 (1 km from agent 1) does not hear it
    torch.testing.assert_close(out[0, 0, 0], torch.tensor([1.0, 12.0 / 120.0]))
    assert out[0, 1].abs().sum() == 0 and out[0, 2].abs().sum() == 0
    assert out[0, 0, 1].abs().sum() == 0  # padding
    # task 4 has only 16 s left: agent 1 cannot make it, so it is nobody's next task
    assert run(torch.full((1, 3, 2), 16.0)).abs().sum() == 0


@pytest.mark.parametrize(
    "cfg",
    [
        SMALL.replace(service_intent=True),
        SMALL.replace(service_intent=True, num_agents=10, arrival_rate=0.6, max_obs_tasks=3),
    ],
)
def test_service_intent_backends_agree_over_whole_episodes(cfg: ScenarioConfig) -> None:
    if ob._kernels is None:
        pytest.skip("numba not installed")
    envs = {b: SwarmEnv(cfg, num_envs=3, seed=4, backend=b) for b in ("numba", "torch")}
    obs = {b: env.reset() for b, env in envs.items()}
    policy = make_policy("greedy-eta", cfg)
    seen = 0
    env = envs["torch"]
    for _ in range(cfg.horizon):
        o = obs["torch"]
        # the kernel and the reference on the same inputs: equal bit for bit
        tslot = env.target.clamp_min(0)
        ends = env.start_time.gather(1, tslot) + env.tasks.service.gather(1, tslot)
        left = torch.where(env.in_service, (ends - env.t).clamp_min(0.0), 0.0)
        args = (env.pos, env.in_service, left, o["task_id"], o["edges"][..., 2] * 400.0)
        args += (o["tasks"][..., 3] * TIME_SCALE, 800.0, 25.0, 5.0, TIME_SCALE)
        ref = ob.service_intent(*args, env.num_task_slots, "torch")
        assert torch.equal(ob.service_intent(*args, env.num_task_slots, "numba"), ref)
        assert torch.equal(o["service_intent"], ref)
        # the two envs' observations agree as the other float keys do
        torch.testing.assert_close(
            obs["numba"]["service_intent"], o["service_intent"], atol=1e-5, rtol=0
        )
        seen += int((o["service_intent"][..., 0] > 0).sum())
        act = policy.act(o)
        obs = {b: env.step(act)[0] for b, env in envs.items()}
    assert seen > 0


def test_default_observation_has_no_service_intent() -> None:
    assert "service_intent" not in SwarmEnv(SMALL).reset()


def test_greedy_eta_turns_its_observation_on_and_defers_to_busy_agents() -> None:
    policy = make_policy("greedy-eta", SMALL)
    assert policy.env_config(SMALL).service_intent
    assert policy.env_config(SMALL).replace(service_intent=False) == SMALL
    with pytest.raises(ValueError, match="service_intent"):
        policy.act(SwarmEnv(SMALL).reset())
    cfg = ScenarioConfig(horizon=150, service_intent=True)  # N = 30, lambda = 0.6
    env = SwarmEnv(cfg, num_envs=2, seed=3)
    obs, deferred = env.reset(), 0
    intent = make_policy("greedy-intent", cfg)
    for _ in range(cfg.horizon):
        actions = policy.act(obs)
        if obs["task_mask"].shape[-1]:
            picked = (actions - 1).clamp_min(0).unsqueeze(-1)
            sooner = obs["service_intent"][..., 0].gather(-1, picked).squeeze(-1) > 0
            assert not bool((sooner & (actions > 0) & obs["free"]).any())
            deferred += int(((actions != intent.act(obs)) & obs["free"]).sum())
        obs, *_ = env.step(actions)
    assert deferred > 0


# ----------------------------------------------------------------- registry and CLI
def test_registered_and_in_the_default_comparison() -> None:
    for name in ("hungarian-eta", "greedy-eta"):
        assert name in POLICIES and name in default_policies()
    assert "rolling-vrptw" in default_policies(experimental=True)
    assert "rolling-vrptw" not in default_policies()  # superseded by match-cover
    assert POLICIES["rolling-vrptw"].slow and POLICIES["clairvoyant"].slow
    assert not POLICIES["hungarian-eta"].slow


def test_cli_evaluates_them(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["evaluate", "--agents", "4", "--episodes", "2", "--set", "horizon=40"]
    for name in ("hungarian-eta", "rolling-vrptw", "greedy-eta"):
        args += ["--policy", name]
    args += ["--policy-opt", "rolling-vrptw.replan=7", "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "rolling-vrptw: 12 re-plans" in out  # 2 episodes x ceil(40 / 7) re-plans
    assert "greedy-eta" in out and "hungarian-eta" in out
    assert main(args[:-3] + ["--policy-opt", "rolling-vrptw.replan=0"]) == 2
    assert capsys.readouterr().err == "stagrl: error: replan must be a positive integer, got 0\n"


def test_release_for_agents_without_a_feasible_task() -> None:
    # one free agent, one task it cannot reach in time: released
    obs = make_obs([(0.0, 0.0)], [(1900.0, 1900.0, 60.0, 20.0, -1)], [False], 0.0)
    assert HungarianETAPolicy(CFG).act(obs).tolist() == [[RELEASE]]


def test_comparison_caps_both_planners(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["evaluate", "--agents", "3", "--episodes", "3", "--offline-episodes", "1"]
    assert main([*args, "--set", "horizon=5", "--no-progress", "--policy", "rolling-vrptw",
                 "--policy", "clairvoyant", "--policy", "hungarian-eta"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    for name in ("rolling-vrptw", "clairvoyant"):
        assert f"{name}: first 1 episodes only (OR-Tools planner" in out
    assert "hungarian-eta: first" not in out

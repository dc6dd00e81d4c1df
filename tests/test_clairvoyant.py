"""Clairvoyant reference: travel bound, the VRPTW on a hand-made episode, executed plans."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from stagrl import ScenarioConfig
from stagrl.cli import main
from stagrl.env import SwarmEnv
from stagrl.env.dynamics import integrate
from stagrl.env.swarm_env import RELEASE
from stagrl.policies import POLICIES, apply, default_policies, make_policy
from stagrl.policies.clairvoyant import (
    ClairvoyantPolicy,
    PlanOptions,
    min_travel_steps,
    plan_episode,
    plan_tasks,
    schedule,
)

CFG = ScenarioConfig()
# small episodes that plan in well under a second
SMALL = ScenarioConfig(
    num_agents=6,
    arrival_rate=0.3,
    horizon=120,
    service_min=10.0,
    service_max=20.0,
    deadline_min=20.0,
    deadline_max=40.0,
)


def steps_to_arrive(dist: float, cfg: ScenarioConfig) -> int:
    """Steps the env's controller takes from rest to be placed on a goal ``dist`` m away."""
    pos, vel = torch.zeros(1, 2), torch.zeros(1, 2)
    goal = torch.tensor([[dist, 0.0]])
    for step in range(1, 10_000):
        pos, vel, arrived = integrate(
            pos, vel, goal, cfg.v_max, cfg.a_max, cfg.dt, cfg.arrival_radius, 1e9
        )
        if bool(arrived.all()):
            return step
    raise AssertionError("never arrived")


# ----------------------------------------------------------------- travel model
def test_travel_bound_is_optimistic_by_at_most_one_step() -> None:
    dists = np.concatenate([np.arange(0.0, 200.0, 0.5), np.arange(200.0, 2830.0, 7.3)])
    slack = np.array([steps_to_arrive(d, CFG) for d in dists]) - min_travel_steps(dists, CFG)
    assert slack.min() == 0  # tight somewhere
    assert slack.max() <= 1  # the documented kinematic slack: never faster, <= 1 step slower


# ----------------------------------------------------------------- the VRPTW, tiny episode
TINY = ScenarioConfig(num_agents=2, horizon=200)
TINY_HOME = np.array([[500.0, 1000.0], [1500.0, 1000.0]])
# tasks 0 and 1 next to agents 0 and 1; tasks 2 and 3 appear at t = 50 with tight deadlines
# that only the agent that served the nearby early task can meet: agent 0 cannot reach task
# 3 in time from task 0 (721 m), and nobody can do 2 and 3 back to back
TINY_TASKS = {
    "pos": np.array([[500.0, 1200.0], [1500.0, 1200.0], [1000.0, 1000.0], [1100.0, 1600.0]]),
    "arrival": np.array([0.0, 0.0, 50.0, 50.0]),
    "deadline": np.array([30.0, 30.0, 60.0, 62.0]),
    "service": np.array([20.0, 20.0, 20.0, 20.0]),
}


def brute_force(home, tasks, cfg) -> tuple[int, float]:
    """Most served tasks, then least distance, over every assignment and order."""
    m, n = len(tasks["arrival"]), len(home)
    best = (0, 0.0)
    for owner in itertools.product(range(-1, n), repeat=m):
        per_agent = [[j for j in range(m) if owner[j] == v] for v in range(n)]
        for orders in itertools.product(*(itertools.permutations(r) for r in per_agent)):
            routes = [list(o) for o in orders]
            try:
                plan = schedule(routes, home, cfg=cfg, **tasks)
            except ValueError:
                continue  # breaks a window
            served = int((plan.agent >= 0).sum())
            dist = route_distance(routes, home, tasks["pos"])
            if served > best[0] or (served == best[0] and dist < best[1] - 1e-9):
                best = (served, dist)
    return best


def route_distance(routes, home, pos) -> float:
    total = 0.0
    for v, route in enumerate(routes):
        here = home[v]
        for j in route:
            total += float(np.linalg.norm(pos[j] - here))
            here = pos[j]
    return total


def test_vrptw_finds_the_known_optimum_of_a_tiny_episode() -> None:
    plan = plan_tasks(TINY_HOME, cfg=TINY, **TINY_TASKS)
    assert plan.routes == [[0, 2], [1, 3]]
    # start times (steps): home -> task 0 is 200 m: ceil(195/25 + 2.5) = 11; task 0 done at
    # 31; 538.5 m to task 2: ceil(533.5/25 + 2.5) = 24 -> 55 (window [51, 60])
    assert plan.start.tolist() == [11.0, 11.0, 55.0, 56.0]
    assert (plan.completed, plan.expired, plan.open) == (4, 0, 0)
    assert plan.predicted_tcr == 100.0
    assert not plan.hit_time_limit
    served, dist = brute_force(TINY_HOME, TINY_TASKS, TINY)
    assert served == 4
    assert route_distance(plan.routes, TINY_HOME, TINY_TASKS["pos"]) == pytest.approx(dist)


def test_vrptw_drops_the_task_that_costs_a_completion() -> None:
    # a fifth task at t = 50 that either agent could serve instead of 2 (or agent 1 instead
    # of 3): one of 2, 3, 4 must be dropped, the optimum drops 4 (the longest detour)
    tasks = {k: v.copy() for k, v in TINY_TASKS.items()}
    tasks["pos"] = np.vstack([tasks["pos"], [[1000.0, 800.0]]])
    tasks["arrival"] = np.append(tasks["arrival"], 50.0)
    tasks["deadline"] = np.append(tasks["deadline"], 60.0)
    tasks["service"] = np.append(tasks["service"], 20.0)
    plan = plan_tasks(TINY_HOME, cfg=TINY, **tasks)
    served, dist = brute_force(TINY_HOME, tasks, TINY)
    assert int((plan.agent >= 0).sum()) == served == 4
    assert route_distance(plan.routes, TINY_HOME, tasks["pos"]) == pytest.approx(dist)
    assert (plan.completed, plan.expired) == (4, 1)  # the dropped one expires at t = 60


def test_schedule_rejects_broken_windows_and_shared_tasks() -> None:
    with pytest.raises(ValueError, match="reaches task 3"):
        schedule([[0, 3], [1, 2]], TINY_HOME, cfg=TINY, **TINY_TASKS)
    with pytest.raises(ValueError, match="in two routes"):
        schedule([[0], [0]], TINY_HOME, cfg=TINY, **TINY_TASKS)


# ----------------------------------------------------------------- executed plans
def run_plan(cfg: ScenarioConfig, seeds: list[int], **options):
    policy = ClairvoyantPolicy(cfg, progress=False, **options)
    env = SwarmEnv(cfg, num_envs=len(seeds), record_events=True)
    obs = env.reset(seeds=seeds)
    policy.reset(len(seeds), seeds)
    for _ in range(cfg.horizon):
        obs, _, done, info = apply(env, policy, obs)
    assert bool(done.all())
    return policy, env, info["episode"]


@pytest.mark.parametrize(("cfg", "seeds"), [(SMALL, [3, 4, 5]), (CFG, [1_000_000])])
def test_executed_plan_keeps_its_windows_up_to_the_kinematic_slack(cfg, seeds) -> None:
    policy, env, episode = run_plan(cfg, seeds, workers=1, time_limit=30.0)
    starts = {(ev["env"], ev["task"]): ev for ev in env.events if ev.get("kind") == "start"}
    checked = missed = 0
    for e, seed in enumerate(seeds):
        plan = policy.plans[seed]
        for v, route in enumerate(plan.routes):
            # until an agent misses a task its route is flown as planned: each service
            # starts no earlier than planned and at most one step per hop later (the
            # kinematic slack); a miss happens only where that slack passes the deadline
            # (or the horizon).
            # After a miss the agent skips ahead and the plan's times no longer apply.
            for j in route:
                bound = plan.start[j] + plan.hops[j] * cfg.dt
                ev = starts.get((e, j))
                if ev is None:
                    latest = min(math.floor(float(env.tasks.deadline[e, j])), cfg.horizon)
                    assert bound > latest * cfg.dt, (seed, j)  # pushed past deadline / horizon
                    missed += 1
                    break
                assert ev["agent"] == v  # served by the agent the plan sent
                assert ev["arrival"] + cfg.dt - 1e-4 <= ev["t"] <= ev["deadline"] + 1e-4
                assert plan.start[j] - 1e-4 <= ev["t"] <= bound + 1e-4, (seed, j)
                checked += 1
        served_by_others = [k for (ee, k) in starts if ee == e and plan.agent[k] < 0]
        assert not served_by_others  # nobody serves a task outside the plan
        assert episode["completed"][e] <= plan.completed
    assert checked > 10 * max(missed, 1)
    assert (episode["acr"] == 0).all()  # plans are disjoint: no two agents share a target


def test_plans_do_not_depend_on_worker_count_or_batching() -> None:
    seeds = [10, 11, 12]
    one = ClairvoyantPolicy(SMALL, workers=1, time_limit=30.0, progress=False).plan(seeds)
    two = ClairvoyantPolicy(SMALL, workers=2, time_limit=30.0, progress=False).plan(seeds)
    alone = plan_episode(SMALL, 11, PlanOptions(time_limit=30.0))
    for a, b in zip(one, two, strict=True):
        assert a.routes == b.routes
        np.testing.assert_array_equal(a.start, b.start)
    assert one[1].routes == alone.routes


def test_plan_is_cached_and_metrics_report_the_prediction() -> None:
    policy = ClairvoyantPolicy(SMALL, workers=1, progress=False)
    first = policy.plan([7, 8])
    assert policy.plan([8, 7])[1] is first[0]
    metrics = policy.plan_metrics()
    assert metrics["seed"].tolist() == [7, 8]
    for k, p in enumerate(first):
        resolved = p.completed + p.expired
        assert metrics["predicted_tcr"][k] == pytest.approx(100.0 * p.completed / resolved)


# ----------------------------------------------------------------- the waypoint
def test_waypoint_flies_to_a_future_task_without_committing() -> None:
    env = SwarmEnv(SMALL, num_envs=1)
    obs = env.reset(seeds=[3])
    future = int(torch.nonzero(env.tasks.arrival[0] > 30.0)[0])
    goal = env.tasks.pos[0, future]
    start = torch.linalg.vector_norm(env.pos[0] - goal, dim=-1)
    for _ in range(10):
        assignment = torch.full((1, SMALL.num_agents), RELEASE)
        obs, *_ = env.step_global(assignment, waypoint=torch.full_like(assignment, future))
        assert (obs["target"] == -1).all() and obs["free"].all()
    assert (torch.linalg.vector_norm(env.pos[0] - goal, dim=-1) < start).all()
    assert float(env.metrics.sums["targeting"][0]) == 0.0  # waypoints are not targets
    release = torch.full((1, SMALL.num_agents), RELEASE)
    bad = torch.full((1, SMALL.num_agents), int(env.tasks.count[0]))
    with pytest.raises(ValueError, match="waypoint .* invalid"):
        env.step_global(release, waypoint=bad)
    with pytest.raises(ValueError, match="for a released agent"):
        env.step_global(torch.full_like(release, -2), waypoint=torch.zeros_like(release))


# ----------------------------------------------------------------- registry and options
def test_registered_and_in_the_default_comparison() -> None:
    assert POLICIES["clairvoyant"] is ClairvoyantPolicy
    assert ClairvoyantPolicy.mode == "global"
    assert "clairvoyant" in default_policies()


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"time_limit": -1.0}, "time_limit must be a positive number, got -1.0"),
        ({"time_limit": 0}, "time_limit must be a positive number, got 0"),
        ({"time_limit": math.nan}, "time_limit must be a positive number, got nan"),
        ({"time_limit": "5"}, "time_limit must be a positive number, got '5'"),
        ({"solution_limit": 0}, "solution_limit must be a positive integer, got 0"),
        ({"solution_limit": 2.5}, "solution_limit must be a positive integer, got 2.5"),
        ({"workers": 0}, "workers must be a positive integer, got 0"),
        ({"workers": True}, "workers must be a positive integer, got True"),
        ({"first_solution": "BEST"}, "first_solution must be one of PARALLEL_CHEAPEST"),
        ({"metaheuristic": "TABU"}, "metaheuristic must be one of GREEDY_DESCENT"),
        ({"progress": "yes"}, "progress must be None or a bool, got 'yes'"),
    ],
)
def test_bad_options_are_one_line_errors(options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as info:
        make_policy("clairvoyant", SMALL, **options)
    assert "\n" not in str(info.value)


def test_reset_needs_the_seeds() -> None:
    policy = ClairvoyantPolicy(SMALL, workers=1)
    with pytest.raises(ValueError, match="needs the 2 episode seeds"):
        policy.reset(2)
    with pytest.raises(RuntimeError, match="call reset"):
        policy.act({"time": torch.zeros(1)})


def test_cli_evaluates_it_and_bad_options_exit_2(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    args = ["evaluate", "--policy", "clairvoyant", "--agents", "3", "--episodes", "2"]
    args += ["--set", "horizon=40", "--no-progress"]
    assert main(args) == 0
    assert "clairvoyant" in capsys.readouterr().out
    # the CLI has no flag for the planner's options yet; a bad value that reaches the
    # constructor ends as one line and exit status 2
    defaults = list(ClairvoyantPolicy.__init__.__defaults__)
    defaults[0] = -1.0  # time_limit
    monkeypatch.setattr(ClairvoyantPolicy.__init__, "__defaults__", tuple(defaults))
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err == "stagrl: error: time_limit must be a positive number, got -1.0\n"

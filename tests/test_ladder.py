"""Idle positioning, the joint matching, and the decentralised auction (policies/coverage.py,
matching.py, auction.py)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import KEEP, RELEASE, SwarmEnv
from stagrl.policies import apply, make_policy
from stagrl.policies.auction import AuctionCoverPolicy, OwnServiceClock
from stagrl.policies.cbba import KEEP_BID, cbaa
from stagrl.policies.coverage import IdlePositioning, lattice_points, lattice_shape
from stagrl.policies.matching import FINISH_PENALTY, JointMatchPolicy, match_costs

CFG = ScenarioConfig(num_agents=4, arrival_rate=0.6)
SCALE = max(CFG.deadline_max, CFG.service_max)  # eq. 11 time normalisation
W = CFG.world_size


# ----------------------------------------------------------------- hand-built observations
def global_obs(agents, tasks, target=None, in_service=None, time=0.0):
    """A one-env centralised observation: ``agents`` [(x, y)] m, ``tasks`` [(x, y, tau_req,
    tau_rem, served)] (s), ``target`` per agent the column it flies to or serves (-1)."""
    n, a = len(agents), len(tasks)
    agent = torch.zeros(1, n, 6)
    agent[0, :, :2] = torch.tensor(agents, dtype=torch.float32) / W
    agent[0, :, 5] = 1.0
    feats = torch.zeros(1, a, 6)
    for j, (x, y, req, rem, served) in enumerate(tasks):
        feats[0, j] = torch.tensor([x / W, y / W, req / SCALE, rem / SCALE, rem / req, served])
    target = torch.tensor([target or [-1] * n])
    in_service = torch.tensor([in_service or [False] * n])
    horizon = CFG.horizon * CFG.dt
    return {
        "agent": agent,
        "global_tasks": feats,
        "global_task_mask": torch.ones(1, a, dtype=torch.bool),
        "global_task_id": torch.arange(a).unsqueeze(0),
        "global_target": target,
        "target": target.clone(),  # task id = column here
        "in_service": in_service,
        "free": target < 0,
        "time_left": torch.full((1, n), (horizon - time) / SCALE),
        "time": torch.tensor([time]),
    }


def test_matching_counts_an_agent_in_service_by_its_finish() -> None:
    # agent 0 serves task 0 at (1000, 1000), free in 5 steps; task 1 is 100 m from it.
    # agent 1 is free, 500 m from task 1: it would get there later than agent 0 does
    obs = global_obs(
        [(1000, 1000), (1500, 1100)],
        [(1000, 1000, 60, 100, 1), (1100, 1000, 60, 100, 0)],
        target=[0, -1],
        in_service=[True, False],
    )
    left = np.array([[5, 0]])
    cost, free, serving = match_costs(obs, CFG, left)
    assert free.tolist() == [[False, True]] and serving.tolist() == [[True, False]]
    assert np.isinf(cost[0, :, 0]).all()  # task 0 is in service: no column
    # ETA 5 s + flight over 100 m (triangular profile: 2 sqrt(100 / 5) s), cost slack + 2 ETA
    eta0 = 5 + 2 * math.sqrt(100 / 5)
    assert cost[0, 0, 1] == pytest.approx((100 - eta0) + 2 * eta0)
    policy = JointMatchPolicy(CFG)
    policy.clock.update = lambda o: left  # the clock as if the service began earlier
    out = policy.act(obs)
    assert out.tolist() == [[KEEP, RELEASE]]  # agent 1 leaves task 1 to agent 0
    assert policy.reserved.tolist() == [[1, -1]]


def test_matching_never_retargets_a_travelling_agent() -> None:
    # agent 0 flies to task 0; agent 1, free, is nearer to task 0 than to task 1
    obs = global_obs(
        [(0, 0), (400, 0), (1900, 1900)],
        [(500, 0, 60, 100, 0), (700, 0, 60, 100, 0)],
        target=[0, -1, -1],
    )
    out = JointMatchPolicy(CFG).act(obs)
    assert out.tolist() == [[KEEP, 1, RELEASE]]  # agent 2: both tasks out of its reach in time


def test_matching_reach_limit_and_most_pairs_first() -> None:
    # agent 0 is 300 m from task 0 and 500 m from task 1; agent 1 700 m and 1118 m.
    # Both pairings are feasible; 0-1 and 1-0 fly 500 + 700 m, 0-0 and 1-1 300 + 1118 m
    obs = global_obs(
        [(0, 0), (1000, 0)],
        [(300, 0, 60, 100, 0), (0, 500, 60, 100, 0)],
    )
    assert JointMatchPolicy(CFG).act(obs).tolist() == [[1, 0]]
    # within 600 m only agent 0 reaches a task: the cheaper one (slack + 2 ETA)
    assert JointMatchPolicy(CFG, reach=600).act(obs).tolist() == [[0, RELEASE]]
    assert JointMatchPolicy(CFG, reach=200).act(obs).tolist() == [[RELEASE, RELEASE]]


def test_matching_can_count_travelling_agents_at_their_finish() -> None:
    # agent 0 flies to task 0 (100 m away, 40 s of service); task 1 is 50 m beyond it.
    # Agent 1 is free, 1400 m from task 1: ETA 61 s against agent 0's 9 + 40 + 6 s
    obs = global_obs(
        [(1550, 1000), (0, 1000)],
        [(1450, 1000, 40, 100, 0), (1400, 1000, 60, 100, 0)],
        target=[0, -1],
    )
    assert JointMatchPolicy(CFG).act(obs).tolist() == [[KEEP, 1]]
    policy = JointMatchPolicy(CFG, travelling=True)
    assert policy.act(obs).tolist() == [[KEEP, RELEASE]]
    assert policy.reserved.tolist() == [[1, -1]]


def test_matching_prefers_a_task_it_can_finish() -> None:
    # 70 s to the horizon: the task with tau_req 80 cannot end in time, the one with 40 can
    obs = global_obs(
        [(1000, 1000)],
        [(1000, 1100, 80, 100, 0), (1000, 1300, 40, 100, 0)],
        time=CFG.horizon * CFG.dt - 70,
    )
    left = np.zeros((1, 1), dtype=np.int64)
    cost, *_ = match_costs(obs, CFG, left)
    assert cost[0, 0, 0] > FINISH_PENALTY > cost[0, 0, 1]
    assert JointMatchPolicy(CFG).act(obs).tolist() == [[1]]
    assert JointMatchPolicy(CFG, finish=False).act(obs).tolist() == [[0]]


@pytest.mark.parametrize(
    "opts", [{"reach": -1}, {"flight_weight": "x"}, {"finish": 1}, {"cover": "ring"}]
)
def test_matching_options_are_checked(opts) -> None:
    with pytest.raises(ValueError, match="match"):
        JointMatchPolicy(CFG, **opts)


# ----------------------------------------------------------------- coverage points
def test_lattice_points() -> None:
    assert lattice_shape(30) == (5, 6) and lattice_shape(4) == (2, 2)
    assert lattice_shape(5) == (2, 3)
    pts = lattice_points(2000.0, 2, 2)
    assert pts.tolist() == [[500, 500], [1500, 500], [500, 1500], [1500, 1500]]


def test_lattice_stations_match_the_start_positions() -> None:
    cover = IdlePositioning(CFG, "lattice")
    start = np.array([[[1900, 1900], [100, 100], [1900, 100], [100, 1900]]], dtype=np.float32)
    obs = {"agent": torch.zeros(1, 4, 6)}
    obs["agent"][0, :, :2] = torch.from_numpy(start) / W
    pts = cover.points(obs).numpy()
    assert pts[0].tolist() == [[1500, 1500], [500, 500], [1500, 500], [500, 1500]]
    obs["agent"][0, :, :2] = 0.5  # later steps: the stations stay
    assert np.array_equal(cover.points(obs).numpy(), pts)
    cover.reset()
    assert cover.points(obs).numpy()[0].std(0).max() > 0  # new episode: new matching


def test_rebalance_skips_the_cells_of_busy_agents() -> None:
    # agent 0 flies to a task in the lower-left cell; agent 1, idle at the lower left, is
    # sent to the nearest other point; agents 2 and 3 to the remaining ones
    obs = global_obs(
        [(400, 400), (500, 450), (1600, 1500), (500, 1600)],
        [(450, 450, 60, 100, 0)],
        target=[0, -1, -1, -1],
    )
    pts = IdlePositioning(CFG, "rebalance").points(obs).numpy()[0]
    assert np.isnan(pts[0]).all()
    assert pts[1].tolist() == [1500, 500] and pts[2].tolist() == [1500, 1500]
    assert pts[3].tolist() == [500, 1500]


def test_lloyd_moves_idle_agents_to_their_voronoi_centroid() -> None:
    cfg = ScenarioConfig(num_agents=2)
    obs = global_obs([(100, 1000), (1900, 1000)], [(1000, 1000, 60, 100, 0)])
    pts = IdlePositioning(cfg, "lloyd", grid=20).points(obs).numpy()[0]
    assert pts.tolist() == [[500, 1000], [1500, 1000]]  # the two halves' centres
    obs["target"][0, 1] = 0  # a busy agent keeps its cell and gets no point
    pts = IdlePositioning(cfg, "lloyd", grid=20).points(obs).numpy()[0]
    assert pts[0].tolist() == [500, 1000] and np.isnan(pts[1]).all()


def test_env_flies_idle_agents_to_their_points() -> None:
    env = SwarmEnv(ScenarioConfig(num_agents=3, arrival_rate=0.01), num_envs=1, seed=3)
    env.reset()
    point = torch.full((1, 3, 2), float("nan"))
    point[0, 0] = torch.tensor([1000.0, 1000.0])
    home = env.home.clone()
    zero = torch.zeros(1, 3, dtype=torch.long)
    for _ in range(200):
        env.step(zero, waypoint=point)
    assert torch.allclose(env.pos[0, 0], torch.tensor([1000.0, 1000.0]))
    assert torch.allclose(env.pos[0, 1:], home[0, 1:])  # NaN: home
    for bad in (torch.full((1, 3, 2), 5000.0), torch.zeros(1, 3)):
        with pytest.raises(ValueError, match="waypoint points"):
            env.step(zero, waypoint=bad)


# ----------------------------------------------------------------- the auction
def local_obs(agents, slots, free, in_service=None, time_left=300.0):
    """A one-env local observation: ``slots[i]`` = [(task id, distance m, tau_req s,
    tau_rem s)] agent i observes (own slots, unclaimed)."""
    n, k = len(agents), max(len(s) for s in slots)
    tasks, edges = torch.zeros(1, n, k, 5), torch.zeros(1, n, k, 3)
    ids = torch.full((1, n, k), -1, dtype=torch.long)
    mask = torch.zeros(1, n, k, dtype=torch.bool)
    for i, row in enumerate(slots):
        for s, (tid, dist, req, rem) in enumerate(row):
            ids[0, i, s], mask[0, i, s] = tid, True
            tasks[0, i, s, 2:] = torch.tensor([req / SCALE, rem / SCALE, rem / req])
            edges[0, i, s, 2] = dist / CFG.obs_radius
    agent = torch.zeros(1, n, 6)
    agent[0, :, :2] = torch.tensor(agents, dtype=torch.float32) / W
    in_service = torch.tensor([in_service or [False] * n])
    free = torch.tensor([free])
    return {
        "agent": agent,
        "tasks": tasks,
        "edges": edges,
        "claims": torch.zeros(1, n, k, 3),
        "task_mask": mask,
        "relayed": torch.zeros(1, n, k, dtype=torch.bool),
        "task_id": ids,
        "free": free,
        "in_service": in_service,
        "target": torch.where(free | in_service, -1, 0),
        "time_left": torch.full((1, n), time_left / SCALE),
    }


def test_auction_nearer_agent_wins_and_the_other_takes_its_next_task() -> None:
    # agents 0 and 1 hear each other and both see task 7; agent 1 is nearer to it
    obs = local_obs(
        [(0, 0), (300, 0)],
        [[(7, 350, 60, 100), (8, 380, 60, 100)], [(7, 50, 60, 100)]],
        free=[True, True],
    )
    policy = AuctionCoverPolicy(ScenarioConfig(num_agents=2), cover="home")
    assert policy.act(obs).tolist() == [[2, 1]]  # agent 0 falls back to task 8
    assert policy.held.tolist() == [[8, 7]]


def test_auction_agent_in_service_reserves_a_task_it_reaches_sooner() -> None:
    # agent 1 serves a task for 10 more steps, 50 m from task 7; agent 0 is 350 m away
    obs = local_obs(
        [(0, 0), (300, 0)],
        [[(7, 350, 60, 100)], [(7, 50, 60, 100)]],
        free=[True, False],
        in_service=[False, True],
    )
    policy = AuctionCoverPolicy(ScenarioConfig(num_agents=2), cover="home")
    policy.clock.update = lambda o: np.array([[0, 10]])
    assert policy.act(obs).tolist() == [[0, 0]]  # agent 0 leaves it
    assert policy.held.tolist() == [[-1, 7]]
    policy.clock.update = lambda o: np.array([[0, 60]])  # busy too long: agent 0 goes
    assert policy.act(obs).tolist() == [[1, 0]]


def test_auction_agents_out_of_range_may_conflict() -> None:
    # 900 m apart (> comm_radius 800): both see task 7 and both take it (counted in ACR)
    obs = local_obs(
        [(0, 0), (900, 0)],
        [[(7, 390, 60, 100)], [(7, 390, 60, 100)]],
        free=[True, True],
    )
    policy = AuctionCoverPolicy(ScenarioConfig(num_agents=2), cover="home")
    assert policy.act(obs).tolist() == [[1, 1]]


def test_cbaa_keeps_a_travelling_agents_task() -> None:
    bids = torch.tensor([[[KEEP_BID, -torch.inf], [-1.0, -2.0]]])  # [1, 2 agents, 2 tasks]
    held, _ = cbaa(bids, torch.ones(1, 2, 2, dtype=torch.bool), rounds=3)
    assert held.tolist() == [[0, 1]]


def test_own_service_clock_counts_from_the_service_start() -> None:
    clock = OwnServiceClock(CFG)
    obs = local_obs([(0, 0)], [[(7, 100, 45.5, 100)]], free=[False])
    obs["target"] = torch.tensor([[7]])
    assert clock.update(obs).tolist() == [[0]]  # travelling: notes tau_req 45.5 s
    obs["in_service"] = torch.tensor([[True]])
    obs["time_left"] = obs["time_left"] - 3 / SCALE
    assert clock.update(obs).tolist() == [[46]]  # ceil(45.5 s) steps
    obs["time_left"] = obs["time_left"] - 10 / SCALE
    assert clock.update(obs).tolist() == [[36]]


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal tensors, NaN equal to NaN."""
    return torch.equal(a.nan_to_num(-1.0), b.nan_to_num(-1.0))


def _hops(adjacency: torch.Tensor, source: int) -> torch.Tensor:
    """``[N]`` hops from agent ``source`` over ``adjacency [N, N]`` (large: unreachable)."""
    n = adjacency.shape[0]
    hops = torch.full((n,), 10**6)
    hops[source], frontier, h = 0, torch.zeros(n, dtype=torch.bool), 0
    frontier[source] = True
    while bool(frontier.any()):
        h += 1
        nxt = adjacency[frontier].any(0) & (hops > h)
        hops[nxt], frontier = h, nxt
    return hops


@pytest.mark.parametrize("name", ["auction-cover", "least-cost-reach-cover", "stagrl-auction"])
def test_decentralised_reads_only_its_own_observation(name: str) -> None:
    """Change everything an agent cannot observe (the global keys, and the observation of
    every agent more than ``rounds`` comm hops away): its action and point stay."""
    cfg = ScenarioConfig(num_agents=30, arrival_rate=1.0, horizon=80)
    policy = make_policy(name, cfg)
    env = SwarmEnv(policy.env_config(cfg), num_envs=1, seed=11)
    obs = env.reset()
    policy.reset(1, [11])
    for _ in range(60):
        obs, *_ = apply(env, policy, obs)
    reference = copy.deepcopy(policy)
    actions, points = reference.act(obs)
    gen = torch.Generator().manual_seed(0)
    poisoned = dict(obs)
    for key in ("global_tasks", "service_left"):
        poisoned[key] = torch.rand(obs[key].shape, generator=gen)
    poisoned["global_target"] = torch.randint(-1, 3, obs["global_target"].shape, generator=gen)
    poisoned["time"] = obs["time"] + 17.0
    a2, p2 = copy.deepcopy(policy).act(poisoned)
    assert torch.equal(a2, actions) and _same(p2, points)

    rounds = getattr(policy, "rounds", 0)
    adjacency = torch.cdist(env.pos[0], env.pos[0]) <= cfg.comm_radius
    checked = 0
    for j in range(cfg.num_agents):
        far = _hops(adjacency, j) > rounds  # [N] agents j's messages cannot reach
        if not bool(far.any()):
            continue
        other = {k: v.clone() for k, v in obs.items()}
        for key in ("tasks", "edges", "claims"):
            other[key][0, j] = torch.rand(other[key][0, j].shape, generator=gen)
        other["task_mask"][0, j] = ~other["task_mask"][0, j]
        other["free"][0, j] = ~other["free"][0, j]
        other["time_left"][0, j] = 0.5
        a3, p3 = copy.deepcopy(policy).act(other)
        assert torch.equal(a3[0, far], actions[0, far]), f"agent {j} changed a far agent"
        assert _same(p3[0, far], points[0, far])
        checked += int(far.sum())
    assert checked > 0  # the episode had agents out of each other's reach


@pytest.mark.parametrize(
    "name", ["match-cover", "auction-cover", "least-cost-reach-cover", "stagrl-auction"]
)
def test_same_seed_same_episode_whatever_the_batch(name: str) -> None:
    from stagrl.experiments.evaluate import run_episodes

    cfg = ScenarioConfig(num_agents=12, arrival_rate=0.6, horizon=60)
    both = run_episodes(name, cfg, episodes=2, seed=5, num_envs=2, progress=False)
    alone = run_episodes(name, cfg, episodes=1, seed=6, num_envs=1, progress=False)
    for key in ("tcr", "completed", "expired", "acr"):
        np.testing.assert_array_equal(both[key][1:], alone[key], err_msg=key)


# ----------------------------------------------------------------- the warm-started ceiling
def test_clairvoyant_warm_start_from_executed_routes() -> None:
    pytest.importorskip("ortools")
    from stagrl.env.tasks import sample_episode
    from stagrl.policies.clairvoyant import (
        ClairvoyantPolicy,
        PlanOptions,
        executed_routes,
        plan_episode,
        schedule,
    )

    cfg = ScenarioConfig(num_agents=6, arrival_rate=0.3, horizon=120)
    (routes,) = executed_routes("match-cover", cfg, [1000000])
    assert len(routes) == 6 and sum(map(len, routes)) > 0
    starts = [j for r in routes for j in r]
    assert len(starts) == len(set(starts))  # a task is started once
    plan = plan_episode(cfg, 1000000, PlanOptions(time_limit=2.0), routes)
    assert plan.stats["warm"]
    # the search only improves on its start, and a drop costs more than any distance:
    # the plan serves at least the tasks the executed routes complete
    ep = sample_episode(cfg, 1000000)
    done = schedule(routes, ep.home, ep.pos, ep.arrival, ep.deadline, ep.service, cfg)
    assert sum(map(len, plan.routes)) >= done.completed > 0
    with pytest.raises(ValueError, match="warm_start must be an online allocator"):
        ClairvoyantPolicy(cfg, warm_start="clairvoyant")


def test_hop_margin_and_finish_shape_the_plan_model() -> None:
    pytest.importorskip("ortools")
    from stagrl.env.tasks import sample_episode
    from stagrl.policies.clairvoyant import (
        PlanOptions,
        feasible_routes,
        min_travel_steps,
        plan_episode,
        schedule,
        service_steps,
    )

    cfg = ScenarioConfig(num_agents=6, arrival_rate=0.3, horizon=120)
    d = np.array([0.0, cfg.arrival_radius, 300.0])
    # the margin is added to hops that move, not to a task where the agent already is
    np.testing.assert_array_equal(min_travel_steps(d, cfg, 2) - min_travel_steps(d, cfg), [0, 0, 2])
    ep = sample_episode(cfg, 1000000)
    args = (ep.home, ep.pos, ep.arrival, ep.deadline, ep.service, cfg)
    plan = plan_episode(cfg, 1000000, PlanOptions(time_limit=2.0, hop_margin=3))
    # the plan keeps every window under its own (slower) travel model ...
    schedule(plan.routes, *args, margin=3)
    # ... and a route that breaks one under that model loses the task it cannot reach
    fast = feasible_routes(plan.routes, *args, margin=3)
    assert fast == [list(r) for r in plan.routes]
    slow = feasible_routes(plan.routes, *args, margin=60)
    assert sum(map(len, slow)) < sum(map(len, plan.routes))
    assert all(set(s) <= set(r) for s, r in zip(slow, plan.routes, strict=True))
    # finish: every planned service ends within the horizon
    fin = plan_episode(cfg, 1000000, PlanOptions(time_limit=2.0, finish=True))
    stay = service_steps(ep.service, cfg)
    served = fin.agent >= 0
    ends = np.rint(fin.start[served] / cfg.dt).astype(int) + stay[served]
    assert served.any() and (ends <= cfg.horizon).all()
    with pytest.raises(ValueError, match="hop_margin"):
        PlanOptions(hop_margin=-1)
    with pytest.raises(ValueError, match="finish"):
        PlanOptions(finish="yes")


def test_refine_continues_a_search_the_time_limit_cut(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("ortools")
    from stagrl.policies import vrptw
    from stagrl.policies.clairvoyant import ClairvoyantPolicy, PlanOptions, plan_episode

    cfg = ScenarioConfig(num_agents=6, arrival_rate=0.3, horizon=120)
    real = vrptw.plan_tasks
    starts: list = []

    def cut(cuts: int):
        # the real search, reported as cut by the time limit for its first ``cuts`` calls
        # (whether a real limit binds depends on the machine's speed)
        def plan_tasks(*args, initial=None, **kwargs):
            starts.append(initial)
            plan = real(*args, initial=initial, **kwargs)
            plan.hit_time_limit = len(starts) <= cuts
            return plan

        return plan_tasks

    monkeypatch.setattr(vrptw, "plan_tasks", cut(10))
    more = plan_episode(cfg, 1000000, PlanOptions(time_limit=2.0), refine=2)
    assert more.stats["searches"] == 3 and len(starts) == 3
    assert starts[0] is None and all(s is not None for s in starts[1:])  # from its own plan
    starts.clear()
    monkeypatch.setattr(vrptw, "plan_tasks", cut(0))  # a local optimum is not repeated
    done = plan_episode(cfg, 1000000, PlanOptions(time_limit=2.0), refine=2)
    assert done.stats["searches"] == 1 and len(starts) == 1
    with pytest.raises(ValueError, match="refine"):
        ClairvoyantPolicy(cfg, refine=-1)
    assert ClairvoyantPolicy(cfg).options.finish is False
    from stagrl.policies import make_policy

    assert make_policy("clairvoyant-finish", cfg).options.finish is True

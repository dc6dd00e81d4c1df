"""Clairvoyant offline reference (ours, not in the paper): the episode planned as a VRPTW.

:class:`ClairvoyantPolicy` (``"clairvoyant"``) knows, before an episode starts, every
task's arrival time, position, deadline and service duration: it regenerates the episode's
task table from the episode seed with the env's own :func:`~stagrl.env.tasks.sample_episode`
(a pure function of the seed). It plans all agents' routes offline as a vehicle-routing
problem with time windows (VRPTW) solved by Google OR-Tools' routing solver, then follows
the plan in the simulator with the normal controller, so its TCR / ART / ACR come from the
same metrics code as every other allocator.

The model (:func:`plan_tasks`), in integer control steps (``dt``):

- one vehicle per agent, starting at its start position at time 0; open routes (every
  vehicle ends at one dummy node reached from anywhere at zero cost and zero time);
- a time dimension with waiting allowed; node j's cumul is its service start, in the
  window ``[arrival_j + dt, min(floor(deadline_j), T)]`` (the env starts service at the
  step after the task appears at the earliest, at or before its deadline, within the
  horizon); transit ``i -> j`` = ``ceil(tau_req_i)`` (the env's completion rule) +
  travel time;
- travel time :func:`min_travel_steps`: ``(d - r) / v_max + v_max / (2 a_max)`` (cruise
  plus the acceleration ramp from rest; ``sqrt(2 (d - r) / a_max)`` for hops too short to
  reach ``v_max``; ``r`` = arrival radius), rounded up to whole steps. It is a lower bound
  on what the arrive controller of eq. 4-5 achieves (the controller also brakes), so the
  plan is optimistic: measured, the controller needs 0 or 1 step more per hop (the
  *kinematic slack*, docs/paper-notes.md);
- arc cost: distance in metres; each task has a drop penalty larger than any route set's
  total distance, so the solver maximises the number of served tasks first and minimises
  distance second. Tasks that could neither complete within the horizon nor expire in it
  (their deadline is past the horizon) cannot change TCR and are left out.

Search: a first solution (``first_solution``, default parallel cheapest insertion), then
local search (``metaheuristic``): by default greedy descent, which stops by itself at a
local optimum (deterministic: the same plan on any machine and any worker count); or
guided local search, which escapes local optima and needs ``solution_limit`` (solutions
found; deterministic) to stop. ``time_limit`` seconds per episode is a wall-clock cap on
either: when it binds the plan depends on the machine's speed, and
:attr:`Plan.hit_time_limit` records it. This is a strong plan found by local search with
optimistic travel, not a proven optimum.

Execution (:meth:`ClairvoyantPolicy.act`, ``mode = "global"``): each agent walks its route.
Its next task, once it has appeared, is its target (a column of ``obs["global_tasks"]``);
before it appears the agent flies to the task's position and waits there
(the ``waypoint`` of :meth:`~stagrl.env.swarm_env.SwarmEnv.step_global`: ``act`` returns
``(assignment, waypoint)``); a route task that has
gone (expired because the agent was late) or can no longer be reached before its deadline
even at full speed is skipped; an agent whose route is done idles (flies home). Energy is
not modelled (with ``ground_when_empty`` an agent that runs dry drops out of its route).
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env.swarm_env import KEEP, RELEASE
from stagrl.env.tasks import sample_episode
from stagrl.policies.base import Policy

METAHEURISTICS = ("GREEDY_DESCENT", "GUIDED_LOCAL_SEARCH")
FIRST_SOLUTIONS = (
    "PARALLEL_CHEAPEST_INSERTION",
    "LOCAL_CHEAPEST_INSERTION",
    "PATH_CHEAPEST_ARC",
    "SAVINGS",
    "AUTOMATIC",
)
_EPS = 1e-6


def _check_positive(name: str, value, integer: bool) -> None:
    kinds = (int,) if integer else (int, float)
    ok = not isinstance(value, bool) and isinstance(value, kinds)
    if not ok or not math.isfinite(value) or not value > 0:
        kind = "integer" if integer else "number"
        raise ValueError(f"{name} must be a positive {kind}, got {value!r}")


@dataclass(frozen=True)
class PlanOptions:
    """Search options of :func:`plan_tasks` (validated here, one-line ``ValueError``)."""

    time_limit: float = 5.0  # s per episode: wall-clock cap on the search
    solution_limit: int | None = None  # stop after this many solutions (None: no limit)
    first_solution: str = "PARALLEL_CHEAPEST_INSERTION"
    metaheuristic: str = "GREEDY_DESCENT"
    hop_margin: int = 0  # steps added to every hop of the travel model (ours; 0: the bound)
    finish: bool = False  # ours: a service counts only if it ends within the horizon

    def __post_init__(self) -> None:
        _check_positive("time_limit", self.time_limit, integer=False)
        ok = isinstance(self.hop_margin, int) and not isinstance(self.hop_margin, bool)
        if not (ok and 0 <= self.hop_margin <= 100):
            raise ValueError(f"hop_margin must be whole steps in [0, 100], got {self.hop_margin!r}")
        if not isinstance(self.finish, bool):
            raise ValueError(f"finish must be true or false, got {self.finish!r}")
        if self.solution_limit is not None:
            _check_positive("solution_limit", self.solution_limit, integer=True)
        if self.metaheuristic not in METAHEURISTICS:
            raise ValueError(
                f"metaheuristic must be one of {', '.join(METAHEURISTICS)}, "
                f"got {self.metaheuristic!r}"
            )
        if self.first_solution not in FIRST_SOLUTIONS:
            raise ValueError(
                f"first_solution must be one of {', '.join(FIRST_SOLUTIONS)}, "
                f"got {self.first_solution!r}"
            )


@dataclass
class Plan:
    """One episode's offline plan. Times in seconds, task ids = env task slots."""

    seed: int | None
    routes: list[list[int]]  # per agent, the task ids it serves, in order
    start: np.ndarray  # [M] planned service start (s); NaN for tasks not served
    agent: np.ndarray  # [M] planned server (-1 none)
    hops: np.ndarray  # [M] position of the task in its route (1 = first; 0 none)
    completed: int  # planned tasks completed within the horizon
    expired: int  # tasks the plan leaves to expire within the horizon
    open: int  # neither (in service at the horizon, or deadline past it)
    solve_seconds: float
    hit_time_limit: bool
    stats: dict = field(default_factory=dict)

    @property
    def predicted_tcr(self) -> float:
        """TCR (%) the plan promises, by the env's metric rules (NaN if nothing resolved)."""
        resolved = self.completed + self.expired
        return 100.0 * self.completed / resolved if resolved else math.nan


# ---------------------------------------------------------------------- travel model
def min_travel_time(
    dist: np.ndarray, v_max: float, a_max: float, arrival_radius: float
) -> np.ndarray:
    """Lower bound (s) on the time to get within ``arrival_radius`` of a point ``dist`` m
    away, starting at rest, with ``|v| <= v_max`` and ``|u| <= a_max`` (eq. 4-5).

    Cruise plus the acceleration ramp, with no braking (the env places an agent on its goal
    once within the radius): ``x / v_max + v_max / (2 a_max)`` for ``x = d - r`` of at least
    ``v_max^2 / (2 a_max)``, else ``sqrt(2 x / a_max)``. Optimistic: the arrive controller
    also brakes, and eq. 4 integrates with the old velocity.
    """
    x = np.maximum(np.asarray(dist, dtype=np.float64) - arrival_radius, 0.0)
    ramp = v_max * v_max / (2.0 * a_max)
    return np.where(x >= ramp, x / v_max + v_max / (2.0 * a_max), np.sqrt(2.0 * x / a_max))


def min_travel_steps(dist: np.ndarray, cfg: ScenarioConfig, margin: int = 0) -> np.ndarray:
    """:func:`min_travel_time` in whole control steps, rounded up (still a lower bound:
    the env's arrivals happen at whole steps), plus ``margin`` steps for every hop that
    moves (beyond the arrival radius). ``int64``, same shape as ``dist``."""
    t = min_travel_time(dist, cfg.v_max, cfg.a_max, cfg.arrival_radius) / cfg.dt
    steps = np.ceil(t - _EPS).astype(np.int64)
    if margin:
        steps = steps + np.where(np.asarray(dist) > cfg.arrival_radius, margin, 0)
    return steps


def service_steps(service: np.ndarray, cfg: ScenarioConfig) -> np.ndarray:
    """Steps an agent stays on site: the env completes a task at the first step with
    ``time - start >= tau_req`` (to 1e-4 s)."""
    return np.ceil((np.asarray(service, dtype=np.float64) - 1e-4) / cfg.dt - _EPS).astype(np.int64)


# ---------------------------------------------------------------------- the VRPTW
def plan_tasks(
    home: np.ndarray,
    pos: np.ndarray,
    arrival: np.ndarray,
    deadline: np.ndarray,
    service: np.ndarray,
    cfg: ScenarioConfig,
    options: PlanOptions | None = None,
    seed: int | None = None,
    ready: np.ndarray | None = None,
    initial: list[list[int]] | None = None,
) -> Plan:
    """Plan every agent's route for one episode's tasks (module docstring: the model).

    ``home [N, 2]`` agents' start positions (m); ``pos [M, 2]``, ``arrival [M]``,
    ``deadline [M]``, ``service [M]`` the tasks (m, s; ``arrival`` on the step grid, as the
    env makes it). ``ready [N]`` (int steps, optional; the rolling planner's): the step at
    which each agent leaves ``home``; without it every agent leaves at step 0 (the
    clairvoyant plan, computed exactly as before). Returns the :class:`Plan`, its schedule
    recomputed forward from the routes (each service starts as early as the windows and the
    travel model allow).

    ``initial`` (optional, ours): per agent the task ids of a first solution to start the
    local search from (a warm start, e.g. an online allocator's executed routes; tasks the
    model leaves out are dropped). When the solver rejects it the search starts cold;
    ``Plan.stats["warm"]`` says which happened.
    """
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    options = options or PlanOptions()
    home = np.asarray(home, dtype=np.float64).reshape(-1, 2)
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    arrival = np.asarray(arrival, dtype=np.float64).reshape(-1)
    deadline = np.asarray(deadline, dtype=np.float64).reshape(-1)
    service = np.asarray(service, dtype=np.float64).reshape(-1)
    n, m = home.shape[0], pos.shape[0]
    if not (arrival.shape == deadline.shape == service.shape == (m,)):
        raise ValueError(
            f"pos [M, 2], arrival, deadline, service [M] must agree, got {list(pos.shape)}, "
            f"{list(arrival.shape)}, {list(deadline.shape)}, {list(service.shape)}"
        )
    horizon = cfg.horizon  # steps
    first = np.rint(arrival / cfg.dt).astype(np.int64) + 1  # earliest start (steps)
    last = np.minimum(np.floor(deadline / cfg.dt + _EPS).astype(np.int64), horizon)
    stay = service_steps(service, cfg)  # [M]
    if options.finish:  # only services that end by the horizon are worth planning
        last = np.minimum(last, horizon - stay)
    can_complete = first + stay <= horizon
    can_expire = deadline < horizon * cfg.dt
    keep = np.flatnonzero((can_complete | can_expire) & (first <= last))  # tasks modelled
    k = keep.size

    # nodes: 0..N-1 agents' starts, N..N+k-1 kept tasks, N+k the dummy end
    pts = np.concatenate([home, pos[keep]])  # [N + k, 2]
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)  # [N + k, N + k] m
    travel = min_travel_steps(dist, cfg, options.hop_margin)  # [N + k, N + k] steps
    stay_node = np.concatenate([np.zeros(n, np.int64), stay[keep]])  # [N + k]
    size = n + k + 1
    transit = np.zeros((size, size), dtype=np.int64)
    transit[: n + k, : n + k] = stay_node[:, None] + travel
    cost = np.zeros((size, size), dtype=np.int64)
    cost[: n + k, : n + k] = np.ceil(dist).astype(np.int64)
    # a drop costs more than any set of arcs: serving one more task always pays
    penalty = int(cost.max(initial=0)) * (n + k) + 1

    manager = pywrapcp.RoutingIndexManager(size, n, list(range(n)), [size - 1] * n)
    routing = pywrapcp.RoutingModel(manager)
    cost_cb = routing.RegisterTransitMatrix(cost.tolist())
    routing.SetArcCostEvaluatorOfAllVehicles(cost_cb)
    time_cb = routing.RegisterTransitMatrix(transit.tolist())
    routing.AddDimension(time_cb, horizon, horizon, ready is None, "time")
    clock = routing.GetDimensionOrDie("time")
    if ready is not None:  # each vehicle leaves its start at its own step (rolling plans)
        ready = np.minimum(np.asarray(ready, dtype=np.int64).reshape(-1), horizon)
        if ready.shape != (n,):
            raise ValueError(f"ready must be [N] = [{n}], got {list(ready.shape)}")
        for v in range(n):
            clock.CumulVar(routing.Start(v)).SetRange(int(ready[v]), int(ready[v]))
    for q, j in enumerate(keep):
        index = manager.NodeToIndex(n + q)
        clock.CumulVar(index).SetRange(int(first[j]), int(last[j]))
        routing.AddDisjunction([index], penalty)

    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = getattr(
        routing_enums_pb2.FirstSolutionStrategy, options.first_solution
    )
    params.local_search_metaheuristic = getattr(
        routing_enums_pb2.LocalSearchMetaheuristic, options.metaheuristic
    )
    if options.solution_limit is not None:
        params.solution_limit = options.solution_limit
    params.time_limit.FromMilliseconds(max(1, int(1000 * options.time_limit)))
    # the per-neighbour completion search has its own wall-clock limit (100 ms by default);
    # give it the whole budget so that only time_limit can make the search speed-dependent
    params.lns_time_limit.FromMilliseconds(max(1, int(1000 * options.time_limit)))
    t0 = time.perf_counter()
    start = None
    if initial is not None:
        node = {int(j): n + q for q, j in enumerate(keep)}  # task id -> model node
        if len(initial) != n:
            raise ValueError(f"initial must hold {n} routes, got {len(initial)}")
        modelled = [[int(j) for j in r if int(j) in node] for r in initial]
        margin = options.hop_margin
        modelled = feasible_routes(
            modelled, home, pos, arrival, deadline, service, cfg, ready, margin, options.finish
        )
        first_routes = [[node[j] for j in r] for r in modelled]
        routing.CloseModelWithParameters(params)
        start = routing.ReadAssignmentFromRoutes(first_routes, True)
    if start is not None:
        solution = routing.SolveFromAssignmentWithParameters(start, params)
    else:
        solution = routing.SolveWithParameters(params)
    seconds = time.perf_counter() - t0
    status = routing.status()
    hit_time_limit = seconds >= 0.98 * options.time_limit or status == 4  # ROUTING_FAIL_TIMEOUT

    routes: list[list[int]] = [[] for _ in range(n)]
    if solution is not None:
        for v in range(n):
            index = solution.Value(routing.NextVar(routing.Start(v)))
            while not routing.IsEnd(index):
                routes[v].append(int(keep[manager.IndexToNode(index) - n]))
                index = solution.Value(routing.NextVar(index))
    plan = schedule(routes, home, pos, arrival, deadline, service, cfg, ready, options.hop_margin)
    plan.seed, plan.solve_seconds, plan.hit_time_limit = seed, seconds, hit_time_limit
    plan.stats = {"modelled": int(k), "tasks": int(m), "status": int(status)}
    plan.stats["warm"] = start is not None
    return plan


def schedule(
    routes: list[list[int]],
    home: np.ndarray,
    pos: np.ndarray,
    arrival: np.ndarray,
    deadline: np.ndarray,
    service: np.ndarray,
    cfg: ScenarioConfig,
    ready: np.ndarray | None = None,
    margin: int = 0,
) -> Plan:
    """The earliest service starts of ``routes`` under the travel model (``margin``: its
    :attr:`PlanOptions.hop_margin`), and the counts the env's metric rules would give
    (``ValueError`` if a route breaks a window). ``ready [N]``: the step each agent leaves
    its start (default 0)."""
    m = pos.shape[0]
    start = np.full(m, math.nan)
    agent = np.full(m, -1, dtype=np.int64)
    hops = np.zeros(m, dtype=np.int64)
    first = np.rint(np.asarray(arrival) / cfg.dt).astype(np.int64) + 1
    last = np.minimum(np.floor(np.asarray(deadline) / cfg.dt + _EPS), cfg.horizon)
    stay = service_steps(service, cfg)
    for v, route in enumerate(routes):
        free_at = 0 if ready is None else int(ready[v])  # step the agent leaves its start
        here = np.asarray(home[v], dtype=np.float64)
        for h, j in enumerate(route, 1):
            if agent[j] >= 0:
                raise ValueError(f"task {j} is in two routes (agents {agent[j]} and {v})")
            hop = int(min_travel_steps(np.linalg.norm(pos[j] - here), cfg, margin))
            s = max(free_at + hop, int(first[j]))
            if s > last[j]:
                raise ValueError(f"route of agent {v} reaches task {j} at step {s} > {last[j]}")
            start[j], agent[j], hops[j] = s * cfg.dt, v, h
            here, free_at = np.asarray(pos[j], dtype=np.float64), s + int(stay[j])
    served = agent >= 0
    done = served & (np.rint(np.nan_to_num(start / cfg.dt)).astype(np.int64) + stay <= cfg.horizon)
    expired = ~served & (np.asarray(deadline) < cfg.horizon * cfg.dt)
    return Plan(
        seed=None,
        routes=[list(r) for r in routes],
        start=start,
        agent=agent,
        hops=hops,
        completed=int(done.sum()),
        expired=int(expired.sum()),
        open=int(m - done.sum() - expired.sum()),
        solve_seconds=0.0,
        hit_time_limit=False,
    )


def feasible_routes(
    routes: list[list[int]],
    home: np.ndarray,
    pos: np.ndarray,
    arrival: np.ndarray,
    deadline: np.ndarray,
    service: np.ndarray,
    cfg: ScenarioConfig,
    ready: np.ndarray | None = None,
    margin: int = 0,
    finish: bool = False,
) -> list[list[int]]:
    """``routes`` with every task the travel model cannot reach inside its window dropped,
    walking each route forward as :func:`schedule` does: what an online allocator
    executed under the real dynamics can be late in a model with ``margin`` > 0, and the
    solver rejects a first solution that breaks a window (it would then start cold).
    ``finish``: :attr:`PlanOptions.finish`'s windows."""
    first = np.rint(np.asarray(arrival) / cfg.dt).astype(np.int64) + 1
    last = np.minimum(np.floor(np.asarray(deadline) / cfg.dt + _EPS), cfg.horizon)
    stay = service_steps(service, cfg)
    if finish:
        last = np.minimum(last, cfg.horizon - stay)
    out: list[list[int]] = []
    for v, route in enumerate(routes):
        free_at = 0 if ready is None else int(ready[v])
        here, kept = np.asarray(home[v], dtype=np.float64), []
        for j in route:
            j = int(j)
            hop = int(min_travel_steps(np.linalg.norm(pos[j] - here), cfg, margin))
            s = max(free_at + hop, int(first[j]))
            if s > last[j]:
                continue
            kept.append(j)
            here, free_at = np.asarray(pos[j], dtype=np.float64), s + int(stay[j])
        out.append(kept)
    return out


def plan_episode(
    cfg: ScenarioConfig,
    seed: int,
    options: PlanOptions | None = None,
    initial: list[list[int]] | None = None,
    refine: int = 0,
) -> Plan:
    """:func:`plan_tasks` for the episode the env draws from ``seed``, with the env's own
    float32 task values (``TaskTable``); ``initial``: a warm start (:func:`plan_tasks`).
    ``refine`` (ours): while the last search stopped at the time limit, up to ``refine``
    more searches, each starting from the previous plan's routes (a search that stopped at
    a local optimum is not repeated: greedy descent would return it unchanged); the plan's
    ``stats["searches"]`` counts them."""
    ep = sample_episode(cfg, seed)
    f32 = np.float32
    tasks = (ep.pos.astype(f32), ep.arrival.astype(f32), ep.deadline.astype(f32))
    args = (ep.home.astype(f32), *tasks, ep.service.astype(f32), cfg, options)
    plan = plan_tasks(*args, seed=seed, initial=initial)
    searches, seconds = 1, plan.solve_seconds
    while plan.hit_time_limit and searches <= refine:
        again = plan_tasks(*args, seed=seed, initial=plan.routes)
        searches, seconds = searches + 1, seconds + again.solve_seconds
        # greedy descent from a solution never ends worse in the model's own objective
        plan = again if again.completed >= plan.completed else plan
        plan.hit_time_limit = again.hit_time_limit
    plan.solve_seconds = seconds
    plan.stats["searches"] = searches
    return plan


def _plan_job(job: tuple) -> Plan:
    return plan_episode(*job)


def executed_routes(name: str, cfg: ScenarioConfig, seeds: list[int]) -> list[list[list[int]]]:
    """Per episode of ``seeds``, per agent, the task ids the online allocator ``name``
    started serving, in order (its executed routes: a warm start for :func:`plan_tasks`)."""
    from stagrl.env.swarm_env import SwarmEnv
    from stagrl.policies import apply, make_policy

    policy = make_policy(name, cfg)
    if policy.offline:
        raise ValueError(f"warm_start must be an online allocator, got {name!r}")
    env = SwarmEnv(policy.env_config(cfg), num_envs=len(seeds), record_events=True)
    with torch.inference_mode():
        obs = env.reset(seeds=list(seeds))
        policy.reset(len(seeds), list(seeds))
        for _ in range(cfg.horizon):
            obs, *_ = apply(env, policy, obs)
    routes = [[[] for _ in range(cfg.num_agents)] for _ in seeds]
    for ev in env.events:  # in time order
        if ev["kind"] == "start":
            routes[ev["env"]][ev["agent"]].append(int(ev["task"]))
    return routes


# ---------------------------------------------------------------------- the policy
class ClairvoyantPolicy(Policy):
    """Offline VRPTW plan of the whole episode (OR-Tools), then followed step by step.

    Options: ``time_limit`` (s per episode, default 5): wall-clock cap on each episode's
    search; ``solution_limit`` (default None: no limit): stop after that many solutions;
    ``first_solution`` (an OR-Tools first-solution strategy, default
    ``"PARALLEL_CHEAPEST_INSERTION"``); ``metaheuristic`` (``"GREEDY_DESCENT"``, the
    default, or ``"GUIDED_LOCAL_SEARCH"``, which needs ``solution_limit`` to stop before
    ``time_limit``); ``workers`` (default ``os.cpu_count()``): processes
    planning episodes in parallel (the plans do not depend on it); ``progress`` (default
    ``None``: a bar on a terminal only); ``warm_start`` (default None; ours): the name of
    an online allocator whose executed routes on the same episode
    (:func:`executed_routes`) start the search; ``refine`` (default 0; ours): up to that
    many more searches from its own previous plan while the time limit cut the last one
    (:func:`plan_episode`); ``hop_margin`` (whole steps, default 0; ours): added to every
    hop of the travel model (:attr:`PlanOptions.hop_margin`: a plan the arrive controller
    can keep, where the bound is optimistic); ``finish`` (default False here; ours): plan only
    services that end by the horizon (:attr:`PlanOptions.finish`). Plans are cached by
    seed, so a second reset with the same seeds does not plan again. :meth:`plan_metrics`
    gives the plans' own numbers.
    """

    name = "clairvoyant"
    cost = 3.0
    offline = True
    slow = True
    mode = "global"
    description = "offline VRPTW plan knowing every future task (OR-Tools), then followed"
    finish_default = False

    def __init__(
        self,
        config: ScenarioConfig,
        time_limit: float = 5.0,
        solution_limit: int | None = None,
        first_solution: str = "PARALLEL_CHEAPEST_INSERTION",
        metaheuristic: str = "GREEDY_DESCENT",
        workers: int | None = None,
        progress: bool | None = None,
        warm_start: str | None = None,
        refine: int = 0,
        hop_margin: int = 0,
        finish: bool | None = None,
    ) -> None:
        super().__init__(config)
        finish = self.finish_default if finish is None else finish
        self.options = PlanOptions(
            time_limit, solution_limit, first_solution, metaheuristic, hop_margin, finish
        )
        ok = isinstance(refine, int) and not isinstance(refine, bool)
        if not (ok and 0 <= refine <= 100):
            raise ValueError(
                f"refine must be a whole number of searches in [0, 100], got {refine!r}"
            )
        self.refine = refine
        from stagrl.policies import POLICIES

        if warm_start is not None and (warm_start not in POLICIES or POLICIES[warm_start].offline):
            online = ", ".join(n for n, c in POLICIES.items() if not c.offline)
            raise ValueError(
                f"warm_start must be an online allocator ({online}), got {warm_start!r}"
            )
        self.warm_start = warm_start
        if workers is None:
            workers = os.cpu_count() or 1
        _check_positive("workers", workers, integer=True)
        if progress is not None and not isinstance(progress, bool):
            raise ValueError(f"progress must be None or a bool, got {progress!r}")
        self.workers = workers
        self.progress = progress
        self.plans: dict[int, Plan] = {}  # by episode seed
        self._seeds: list[int] = []

    # -- planning -------------------------------------------------------------------------
    def plan(self, seeds: list[int]) -> list[Plan]:
        """Plans of the episodes ``seeds`` (computed in parallel, cached by seed)."""
        from tqdm.auto import tqdm

        todo = [s for s in dict.fromkeys(seeds) if s not in self.plans]
        if self.warm_start is not None and todo:
            first = executed_routes(self.warm_start, self.cfg, todo)
            jobs = [
                (self.cfg, s, self.options, r, self.refine)
                for s, r in zip(todo, first, strict=True)
            ]
        else:
            jobs = [(self.cfg, s, self.options, None, self.refine) for s in todo]
        show = None if self.progress is None else self.progress  # None: on a terminal only
        bar = tqdm(
            total=len(jobs),
            desc="clairvoyant plans",
            unit="episode",
            leave=False,
            disable=True if not jobs else (None if show is None else not show),
        )
        with bar:
            if self.workers == 1 or len(jobs) <= 1:
                for job in jobs:
                    self.plans[job[1]] = _plan_job(job)
                    bar.update(1)
            else:
                import multiprocessing

                # fork where there is one: workers run numpy and OR-Tools only (no torch op
                # that could meet the parent's thread pools), and spawn would re-run the
                # caller's main module, which scripts without a __main__ guard cannot take
                methods = multiprocessing.get_all_start_methods()
                ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
                workers = min(self.workers, len(jobs))
                with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                    for plan in pool.map(_plan_job, jobs):
                        self.plans[plan.seed] = plan
                        bar.update(1)
        return [self.plans[s] for s in seeds]

    def plan_metrics(self, seeds: list[int] | None = None) -> dict[str, np.ndarray]:
        """Per-episode plan numbers ``{key: [episodes]}`` for ``seeds`` (default: every
        plan made, by seed): predicted TCR (%), completed / expired / open counts, solver
        seconds and whether the time limit cut the search."""
        seeds = sorted(self.plans) if seeds is None else list(seeds)
        plans = [self.plans[s] for s in seeds]
        return {
            "seed": np.array(seeds, dtype=np.int64),
            "predicted_tcr": np.array([p.predicted_tcr for p in plans]),
            "completed": np.array([p.completed for p in plans], dtype=np.float64),
            "expired": np.array([p.expired for p in plans], dtype=np.float64),
            "open": np.array([p.open for p in plans], dtype=np.float64),
            "solve_seconds": np.array([p.solve_seconds for p in plans]),
            "hit_time_limit": np.array([p.hit_time_limit for p in plans]),
            "warm": np.array([bool(p.stats.get("warm", False)) for p in plans]),
            "searches": np.array([p.stats.get("searches", 1) for p in plans], dtype=np.float64),
        }

    # -- execution ------------------------------------------------------------------------
    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        if seeds is None or len(seeds) != num_envs:
            raise ValueError(
                f"clairvoyant needs the {num_envs} episode seeds in reset(num_envs, seeds) "
                f"to regenerate their tasks, got {seeds!r}"
            )
        plans = self.plan([int(s) for s in seeds])
        n = self.cfg.num_agents
        width = max([len(r) for p in plans for r in p.routes] + [0]) + 1
        self._route = np.full((num_envs, n, width), -1, dtype=np.int64)  # [E, N, L] task ids
        for e, p in enumerate(plans):
            if len(p.routes) != n:
                raise ValueError(f"plan for seed {p.seed} has {len(p.routes)} routes, want {n}")
            for i, r in enumerate(p.routes):
                self._route[e, i, : len(r)] = r
        self._step = np.zeros((num_envs, n), dtype=np.int64)  # [E, N] place in the route
        eps = [sample_episode(self.cfg, int(s)) for s in seeds]
        m = max(len(ep.arrival) for ep in eps) + 1
        self._arrival = np.full((num_envs, m), np.inf, dtype=np.float32)  # [E, M]
        self._deadline = np.full((num_envs, m), np.inf, dtype=np.float32)
        self._pos = np.zeros((num_envs, m, 2), dtype=np.float32)  # [E, M, 2] m
        for e, ep in enumerate(eps):
            c = len(ep.arrival)
            self._arrival[e, :c], self._deadline[e, :c], self._pos[e, :c] = (
                ep.arrival,
                ep.deadline,
                ep.pos,
            )
        self._seeds = [int(s) for s in seeds]

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        if not self._seeds:
            raise RuntimeError("call reset(num_envs, seeds) before act()")
        cfg = self.cfg
        t = float(obs["time"][0])
        gid = obs["global_task_id"].numpy()  # [E, A]
        busy = obs["global_tasks"][..., 5].numpy() > 0  # [E, A]
        in_service = obs["in_service"].numpy()  # [E, N]
        pos = obs["agent"][..., :2].numpy() * np.float32(cfg.world_size)  # [E, N, 2] m
        e, n = in_service.shape
        a = gid.shape[1]
        m = self._arrival.shape[1]
        # column of each open, unserved task id in the global list (-1: not there)
        column = np.full((e, m + 1), -1, dtype=np.int64)  # [E, M + 1]
        rows = np.repeat(np.arange(e), a)
        ok = (gid >= 0) & ~busy
        column[rows[ok.reshape(-1)], gid[ok]] = np.tile(np.arange(a), e)[ok.reshape(-1)]
        er, nr = np.arange(e)[:, None], np.arange(n)[None]  # [E, 1], [1, N]
        serving = in_service
        for _ in range(self._route.shape[2]):
            task = self._route[er, nr, self._step]  # [E, N] next route task (-1: done)
            tcol = column[er, np.maximum(task, 0)]
            arrived = self._arrival[er, np.maximum(task, 0)] <= t + 1e-4
            dist = np.linalg.norm(self._pos[er, np.maximum(task, 0)] - pos, axis=-1)
            hopeless = t + dist / cfg.v_max > self._deadline[er, np.maximum(task, 0)] + 1e-4
            # gone: appeared but no longer open and unserved (expired, or done by us)
            skip = (task >= 0) & ~serving & ((arrived & (tcol < 0)) | hopeless)
            if not skip.any():
                break
            self._step += skip
        task = self._route[er, nr, self._step]  # [E, N]
        safe = np.maximum(task, 0)
        tcol = column[er, safe]
        out = np.where((task >= 0) & (tcol >= 0), tcol, RELEASE)
        out = np.where(serving, KEEP, out)
        # a route task not yet arrived: idle, flying to where it will appear
        toward = np.where((task >= 0) & (tcol < 0) & ~serving, safe, -1)
        return torch.from_numpy(out.astype(np.int64)), torch.from_numpy(toward.astype(np.int64))


class ClairvoyantFinishPolicy(ClairvoyantPolicy):
    """The clairvoyant plan of services that end by the horizon only (``finish = True``):
    the reference for completed/arrived. ``clairvoyant`` maximises what TCR counts, and a
    service that starts before its deadline but ends after the horizon leaves TCR's
    denominator; planning such services is worth TCR and costs completions, so one plan
    cannot be the ceiling of both measures (docs/studies/01-ladder.md, *Two ceilings*)."""

    name = "clairvoyant-finish"
    description = "clairvoyant plan of the services that end by the horizon (completions)"
    finish_default = True

"""The VRPTW behind the clairvoyant and rolling planners (ours, not in the paper): the
model, its OR-Tools search, the travel model and the forward schedule of a plan.

:mod:`stagrl.policies.clairvoyant` follows these plans in the simulator; its names
re-export everything here.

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
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from stagrl.config import ScenarioConfig
from stagrl.env.tasks import sample_episode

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
    options = options or PlanOptions()
    home, pos, arrival, deadline, service = _task_arrays(home, pos, arrival, deadline, service)
    n, m = home.shape[0], pos.shape[0]
    first, last, stay, keep = _windows(arrival, deadline, service, cfg, options.finish)
    model = _Model(home, pos, stay, keep, first, last, cfg, options.hop_margin, ready)
    params = _search_params(options)
    ready = model.ready

    t0 = time.perf_counter()
    start = None
    if initial is not None:
        modelled = _modelled_routes(initial, keep, n)
        margin = options.hop_margin
        modelled = feasible_routes(
            modelled, home, pos, arrival, deadline, service, cfg, ready, margin, options.finish
        )
        start = model.read_routes(modelled, params)
    if start is not None:
        solution = model.routing.SolveFromAssignmentWithParameters(start, params)
    else:
        solution = model.routing.SolveWithParameters(params)
    seconds = time.perf_counter() - t0
    status = model.routing.status()
    hit_time_limit = seconds >= 0.98 * options.time_limit or status == 4  # ROUTING_FAIL_TIMEOUT

    routes = model.routes(solution)
    plan = schedule(routes, home, pos, arrival, deadline, service, cfg, ready, options.hop_margin)
    plan.seed, plan.solve_seconds, plan.hit_time_limit = seed, seconds, hit_time_limit
    plan.stats = {"modelled": int(keep.size), "tasks": int(m), "status": int(status)}
    plan.stats["warm"] = start is not None
    return plan


def _task_arrays(home, pos, arrival, deadline, service) -> tuple[np.ndarray, ...]:
    """The inputs of :func:`plan_tasks` as float64 arrays, their shapes checked."""
    home = np.asarray(home, dtype=np.float64).reshape(-1, 2)
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    arrival = np.asarray(arrival, dtype=np.float64).reshape(-1)
    deadline = np.asarray(deadline, dtype=np.float64).reshape(-1)
    service = np.asarray(service, dtype=np.float64).reshape(-1)
    m = pos.shape[0]
    if not (arrival.shape == deadline.shape == service.shape == (m,)):
        raise ValueError(
            f"pos [M, 2], arrival, deadline, service [M] must agree, got {list(pos.shape)}, "
            f"{list(arrival.shape)}, {list(deadline.shape)}, {list(service.shape)}"
        )
    return home, pos, arrival, deadline, service


def _windows(
    arrival: np.ndarray, deadline: np.ndarray, service: np.ndarray, cfg: ScenarioConfig, finish
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Service-start windows ``[first, last]`` and time on site ``stay`` (steps, ``[M]``
    each), and the ids of the tasks modelled (those that can complete within the horizon or
    expire in it)."""
    horizon = cfg.horizon  # steps
    first = np.rint(arrival / cfg.dt).astype(np.int64) + 1  # earliest start (steps)
    last = np.minimum(np.floor(deadline / cfg.dt + _EPS).astype(np.int64), horizon)
    stay = service_steps(service, cfg)  # [M]
    if finish:  # only services that end by the horizon are worth planning
        last = np.minimum(last, horizon - stay)
    can_complete = first + stay <= horizon
    can_expire = deadline < horizon * cfg.dt
    keep = np.flatnonzero((can_complete | can_expire) & (first <= last))  # tasks modelled
    return first, last, stay, keep


def _search_params(options: PlanOptions):
    """OR-Tools search parameters for ``options``."""
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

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
    return params


def _modelled_routes(initial: list[list[int]], keep: np.ndarray, n: int) -> list[list[int]]:
    """``initial`` (per agent, task ids) with the tasks the model leaves out dropped."""
    node = {int(j): n + q for q, j in enumerate(keep)}  # task id -> model node
    if len(initial) != n:
        raise ValueError(f"initial must hold {n} routes, got {len(initial)}")
    return [[int(j) for j in r if int(j) in node] for r in initial]


class _Model:
    """The OR-Tools routing model of one planning problem.

    Nodes: ``0..N-1`` the agents' starts, ``N..N+k-1`` the ``k`` kept tasks, ``N+k`` the
    dummy end. ``ready`` is the clipped ``ready [N]`` (steps) or None.
    """

    def __init__(self, home, pos, stay, keep, first, last, cfg, margin, ready) -> None:
        from ortools.constraint_solver import pywrapcp

        n, k = home.shape[0], keep.size
        horizon = cfg.horizon
        pts = np.concatenate([home, pos[keep]])  # [N + k, 2]
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)  # [N + k, N + k] m
        travel = min_travel_steps(dist, cfg, margin)  # [N + k, N + k] steps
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
        self.n, self.keep, self.ready = n, keep, ready
        self.manager, self.routing = manager, routing

    def read_routes(self, routes: list[list[int]], params):
        """Close the model and read ``routes`` (task ids) as a first solution (None when
        the solver rejects it)."""
        node = {int(j): self.n + q for q, j in enumerate(self.keep)}  # task id -> model node
        first_routes = [[node[j] for j in r] for r in routes]
        self.routing.CloseModelWithParameters(params)
        return self.routing.ReadAssignmentFromRoutes(first_routes, True)

    def routes(self, solution) -> list[list[int]]:
        """Per agent, the task ids ``solution`` serves, in order (empty without one)."""
        routing, manager, n = self.routing, self.manager, self.n
        routes: list[list[int]] = [[] for _ in range(n)]
        if solution is not None:
            for v in range(n):
                index = solution.Value(routing.NextVar(routing.Start(v)))
                while not routing.IsEnd(index):
                    routes[v].append(int(self.keep[manager.IndexToNode(index) - n]))
                    index = solution.Value(routing.NextVar(index))
        return routes


def _walk(
    routes: list[list[int]], home: np.ndarray, pos: np.ndarray, windows: tuple,
    cfg: ScenarioConfig, ready: np.ndarray | None, margin: int, skip_late: bool,
    owner: np.ndarray | None = None,
) -> list[list[tuple[int, int]]]:  # fmt: skip
    """Each route walked forward under the travel model: per agent its ``(task, start
    step)`` pairs, each service as early as the window and the hop allow. A task reached
    after its window is dropped (``skip_late``) or a ``ValueError``; with ``owner`` ([M],
    -1 = nobody), a task already owned is a ``ValueError`` and each task walked is owned."""
    first, last, stay = windows
    out = []
    for v, route in enumerate(routes):
        free_at = 0 if ready is None else int(ready[v])  # step the agent leaves its start
        here, kept = np.asarray(home[v], dtype=np.float64), []
        for j in map(int, route):
            if owner is not None:
                if owner[j] >= 0:
                    raise ValueError(f"task {j} is in two routes (agents {owner[j]} and {v})")
                owner[j] = v
            hop = int(min_travel_steps(np.linalg.norm(pos[j] - here), cfg, margin))
            s = max(free_at + hop, int(first[j]))
            if s > last[j]:
                if skip_late:
                    continue
                raise ValueError(f"route of agent {v} reaches task {j} at step {s} > {last[j]}")
            kept.append((j, s))
            here, free_at = np.asarray(pos[j], dtype=np.float64), s + int(stay[j])
        out.append(kept)
    return out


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
    windows = _windows(np.asarray(arrival), np.asarray(deadline), service, cfg, False)[:3]
    stay = windows[2]
    walked = _walk(routes, home, pos, windows, cfg, ready, margin, False, owner=agent)
    for route in walked:
        for h, (j, s) in enumerate(route, 1):
            start[j], hops[j] = s * cfg.dt, h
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
    windows = _windows(np.asarray(arrival), np.asarray(deadline), service, cfg, finish)[:3]
    walked = _walk(routes, home, pos, windows, cfg, ready, margin, skip_late=True)
    return [[j for j, _ in route] for route in walked]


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

"""Clairvoyant offline reference (ours, not in the paper): the episode planned as a VRPTW.

:class:`ClairvoyantPolicy` (``"clairvoyant"``) knows, before an episode starts, every
task's arrival time, position, deadline and service duration: it regenerates the episode's
task table from the episode seed with the env's own :func:`~stagrl.env.tasks.sample_episode`
(a pure function of the seed). It plans all agents' routes offline as a vehicle-routing
problem with time windows (VRPTW) solved by Google OR-Tools' routing solver, then follows
the plan in the simulator with the normal controller, so its TCR / ART / ACR come from the
same metrics code as every other allocator.

The model (a VRPTW in integer control steps), its OR-Tools search and the travel model live
in :mod:`stagrl.policies.vrptw` (its docstring states them); this module re-exports their
names (``PlanOptions``, ``Plan``, ``plan_tasks``, ``plan_episode``, ``schedule``,
``feasible_routes``, ``min_travel_time``, ``min_travel_steps``, ``service_steps``).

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

import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env.swarm_env import KEEP, RELEASE
from stagrl.env.tasks import sample_episode
from stagrl.policies.base import Policy
from stagrl.policies.vrptw import (  # noqa: F401 (_EPS: re-exported)
    _EPS,
    FIRST_SOLUTIONS,
    METAHEURISTICS,
    Plan,
    PlanOptions,
    _check_positive,
    feasible_routes,
    min_travel_steps,
    min_travel_time,
    plan_episode,
    plan_tasks,
    schedule,
    service_steps,
)

__all__ = [
    "FIRST_SOLUTIONS",
    "METAHEURISTICS",
    "ClairvoyantFinishPolicy",
    "ClairvoyantPolicy",
    "Plan",
    "PlanOptions",
    "executed_routes",
    "feasible_routes",
    "min_travel_steps",
    "min_travel_time",
    "plan_episode",
    "plan_tasks",
    "schedule",
    "service_steps",
]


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

"""Rolling-horizon planning over the tasks that have arrived (ours, not in the paper).

:class:`RollingVRPTWPolicy` (``"rolling-vrptw"``) is the online counterpart of the
clairvoyant reference (:mod:`stagrl.policies.clairvoyant`): it knows only what the global
observation shows (the arrived open tasks), and every ``replan`` steps it plans every
agent's route over them with the clairvoyant planner's VRPTW model
(:func:`~stagrl.policies.clairvoyant.plan_tasks`), then follows the routes in the
simulator until the next re-plan. The model at a re-plan at step ``s`` (time ``t``):

- one vehicle per agent, leaving its current position at step ``s`` (an agent not in
  service, travelling ones included: treated as at rest there) or at the step its service
  ends (an agent in service, from its task's site; :class:`~stagrl.policies.eta.ServiceClock`);
- the open tasks nobody serves, each with service-start window
  ``[s + 1, min(floor(t + tau_rem), T)]`` (the env starts a service one step after the
  decision at the earliest) and service ``ceil(tau_req)`` steps; no task that has not
  arrived is in the model, so no plan can use one;
- the clairvoyant model's travel bound, distance arc costs, drop penalty (most served tasks
  first, distance second) and search options (:class:`~stagrl.policies.clairvoyant.PlanOptions`).

Execution (``mode = "global"``), every step: each agent's next route task (a column of
``obs["global_tasks"]``) is its target; a route task that has gone (served, expired) or
can no longer be reached before its deadline at ``v_max`` is skipped; an agent in service
keeps its task (a route task planned after it stays reserved: no other route holds it);
an agent whose route is done is released (flies home). Tasks that arrive between re-plans
wait for the next one. Service takes at least 40 s by default, longer than any ``replan``
of interest, so in practice an agent executes only its route's first leg before the next
re-plan replaces the route.

Determinism: with the default search (greedy descent) each re-plan stops at a local
optimum by itself, so the routes are a pure function of the observation as long as the
per-solve wall-clock cap ``time_limit`` does not bind (counted in :meth:`solver_stats`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import KEEP, RELEASE
from stagrl.policies.base import Policy
from stagrl.policies.clairvoyant import PlanOptions, _check_positive, plan_tasks
from stagrl.policies.eta import ServiceClock


class RollingVRPTWPolicy(Policy):
    """Re-plan every ``replan`` steps over the arrived open tasks (module docstring).

    Options: ``replan`` (steps between re-plans, default 10); ``time_limit`` (s per solve,
    default 0.5: a wall-clock cap); ``solution_limit``, ``first_solution`` and
    ``metaheuristic`` as for ``clairvoyant`` (defaults: no limit, parallel cheapest
    insertion, greedy descent). After :meth:`act`, ``routes[e][i]`` is agent i's planned
    task ids in env e (episode task ids) as of the last re-plan.
    """

    name = "rolling-vrptw"
    cost = 8.0
    mode = "global"
    slow = True
    description = "re-plan a VRPTW over the arrived tasks every few steps (OR-Tools)"
    # superseded by match-cover (78.4 against 85.6 TCR at N = 30, lambda = 0.6; studies 01
    # and 03) at many times its cost: run it by name, the tables and demo leave it out
    experimental = True

    def __init__(
        self,
        config: ScenarioConfig,
        replan: int = 10,
        time_limit: float = 0.5,
        solution_limit: int | None = None,
        first_solution: str = "PARALLEL_CHEAPEST_INSERTION",
        metaheuristic: str = "GREEDY_DESCENT",
    ) -> None:
        super().__init__(config)
        _check_positive("replan", replan, integer=True)
        self.replan = replan
        self.options = PlanOptions(time_limit, solution_limit, first_solution, metaheuristic)
        self.clock = ServiceClock(config)
        self.routes: list[list[list[int]]] = []
        self._stats = {"solves": 0, "seconds": 0.0, "max_seconds": 0.0, "hit_time_limit": 0}

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        self.clock.reset()
        self.routes = [[[] for _ in range(self.cfg.num_agents)] for _ in range(num_envs)]

    def solver_stats(self) -> dict[str, float]:
        """Re-plans solved so far (every env counts), their mean and largest wall time (s),
        and how many the time limit cut (those depend on the machine's speed)."""
        s = self._stats
        mean = s["seconds"] / s["solves"] if s["solves"] else math.nan
        return {
            "solves": float(s["solves"]),
            "solve_seconds": mean,
            "max_solve_seconds": s["max_seconds"],
            "hit_time_limit": float(s["hit_time_limit"]),
        }

    # -- planning -------------------------------------------------------------------------
    def _plan(self, obs: dict[str, torch.Tensor], left: np.ndarray, e: int) -> None:
        cfg = self.cfg
        time_scale = max(cfg.deadline_max, cfg.service_max)
        t = float(obs["time"][e])
        step = int(round(t / cfg.dt))
        feats = obs["global_tasks"][e].numpy()  # [A, 6]
        open_ = obs["global_task_mask"][e].numpy() & (feats[:, 5] == 0)  # [A]
        gid = obs["global_task_id"][e].numpy()[open_]  # [U] episode task ids
        tasks = feats[open_]  # [U, 6]
        home = obs["agent"][e, :, :2].numpy() * np.float32(cfg.world_size)  # [N, 2] m
        ready = step + left[e]  # [N] the step each agent can leave
        if cfg.ground_when_empty:  # an agent with no energy serves nothing more
            ready = np.where(obs["agent"][e, :, 5].numpy() > 0, ready, cfg.horizon)
        u = tasks.shape[0]
        pos = tasks[:, :2] * np.float32(cfg.world_size)  # [U, 2] m
        plan = plan_tasks(
            home,
            pos,
            np.full(u, t),  # every task in the model has arrived by now
            t + tasks[:, 3].astype(np.float64) * time_scale,  # deadline (s)
            tasks[:, 2].astype(np.float64) * time_scale,  # tau_req (s)
            cfg,
            self.options,
            ready=ready,
        )
        self.routes[e] = [[int(gid[j]) for j in r] for r in plan.routes]
        s = self._stats
        s["solves"] += 1
        s["seconds"] += plan.solve_seconds
        s["max_seconds"] = max(s["max_seconds"], plan.solve_seconds)
        s["hit_time_limit"] += int(plan.hit_time_limit)

    # -- execution ------------------------------------------------------------------------
    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        if not self.routes:
            raise RuntimeError("call reset(num_envs, seeds) before act()")
        cfg = self.cfg
        left = self.clock.update(obs)  # [E, N] steps until free
        in_service = obs["in_service"].numpy()  # [E, N]
        e_n, n = in_service.shape
        if len(self.routes) != e_n:
            raise ValueError(f"reset for {len(self.routes)} envs, got an observation of {e_n}")
        steps = np.rint(obs["time"].numpy() / cfg.dt).astype(np.int64)  # [E]
        for e in np.flatnonzero(steps % self.replan == 0):
            self._plan(obs, left, int(e))
        feats = obs["global_tasks"].numpy()  # [E, A, 6]
        gids = obs["global_task_id"].numpy()  # [E, A]
        pos = obs["agent"][..., :2].numpy() * np.float32(cfg.world_size)  # [E, N, 2] m
        time_scale = max(cfg.deadline_max, cfg.service_max)
        out = np.full((e_n, n), RELEASE, dtype=np.int64)  # [E, N]
        for e in range(e_n):
            # column of each open task nobody serves, by episode task id
            column = {int(g): a for a, g in enumerate(gids[e]) if g >= 0 and feats[e, a, 5] == 0}
            t = float(obs["time"][e])
            for i in range(n):
                if in_service[e, i]:
                    out[e, i] = KEEP
                    continue
                route = self.routes[e][i]
                while route:
                    a = column.get(route[0], -1)
                    if a >= 0:
                        d = float(np.linalg.norm(feats[e, a, :2] * cfg.world_size - pos[e, i]))
                        deadline = t + float(feats[e, a, 3]) * time_scale
                        if t + d / cfg.v_max <= deadline + 1e-4:
                            out[e, i] = a
                            break
                    route.pop(0)  # gone, or hopeless even at full speed: skip it
        return torch.from_numpy(out)

"""Availability-aware matching (ours, not in the paper): ``hungarian-eta``.

:class:`HungarianETAPolicy` is :class:`~stagrl.policies.hungarian.DeadlineHungarianPolicy`
(``hungarian-dl``) extended to the agents that are still in service. Every step it matches
*all* agents, in service or not, to the open tasks nobody serves; an agent in service is
available when its service ends. The exact rule (docs/paper-notes.md, *hungarian-eta*):

- pair cost = estimated time until agent i could start serving task j:
  ``ETA_ij = r_i + travel_time(d_ij)``, with ``r_i`` the time left of i's service (0 for
  an agent not in service) and :func:`~stagrl.policies.hungarian.travel_time`
  ``d / v_max + v_max / a_max`` from i's current position (an agent in service is on its
  task's site);
- a pair is feasible only when ``ETA_ij <= tau_rem_j``;
- :func:`~stagrl.policies.hungarian.assign_batch`: the most feasible pairs, then the least
  total ETA;
- an agent in service keeps its task (``KEEP``); a task matched to it is *reserved*: no
  other agent is sent there this step (the matching is one-to-one). The matching is
  re-solved every step, so a reservation lasts only as long as it stays optimal;
- an agent not in service gets its matched task (re-targeting a travelling agent is
  allowed, as in ``hungarian-dl``) or is released (``RELEASE``: flies home).

Among agents not in service the ETA is the distance divided by ``v_max`` plus one constant,
so with nobody in service the matching is ``hungarian-dl``'s.

The time left of a service is not in the observation; :class:`ServiceClock` reads it off
the sequence of observations (the step at which an agent is first seen in service is its
service start, and the env completes a task after ``ceil(tau_req)`` steps).
"""

from __future__ import annotations

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import KEEP, RELEASE
from stagrl.policies.base import Policy
from stagrl.policies.clairvoyant import service_steps
from stagrl.policies.hungarian import assign_batch, pair_distances, travel_time


class ServiceClock:
    """Time left of each agent's service, tracked from consecutive observations (ours).

    :meth:`update` must see every observation of an episode in order (call :meth:`reset`
    after each ``env.reset()``). An agent seen in service for a task it was not serving at
    the previous observation started that service at this observation's time (the env
    starts services at step times); it is free again ``service_steps(tau_req)`` steps
    later, as the env's completion rule says. An agent already in service at the first
    observation seen is taken to have just started (the conservative estimate).
    """

    def __init__(self, config: ScenarioConfig) -> None:
        self.cfg = config
        self.time_scale = max(config.deadline_max, config.service_max)
        self._start: np.ndarray | None = None  # [E, N] service start step (-1: none)
        self._task: np.ndarray | None = None  # [E, N] task id served (-1: none)

    def reset(self) -> None:
        self._start = self._task = None

    def update(self, obs: dict[str, torch.Tensor]) -> np.ndarray:
        """``[E, N]`` int64 steps until each agent is free (0 when not in service)."""
        in_service = obs["in_service"].numpy()  # [E, N]
        target = obs["target"].numpy()  # [E, N] task id
        step = np.rint(obs["time"].numpy() / self.cfg.dt).astype(np.int64)  # [E]
        task = np.where(in_service, target, -1)  # [E, N]
        if self._start is None or self._start.shape != task.shape:
            self._start = np.full(task.shape, -1, dtype=np.int64)
            self._task = np.full(task.shape, -1, dtype=np.int64)
        new = in_service & (task != self._task)
        self._start = np.where(new, step[:, None], np.where(in_service, self._start, -1))
        self._task = task
        col = obs["global_target"].numpy()  # [E, N] column of the target (-1 none)
        feats = obs["global_tasks"].numpy()  # [E, A, 6]
        if feats.shape[1] == 0:
            return np.zeros(task.shape, dtype=np.int64)
        tau_req = np.take_along_axis(feats[..., 2], np.maximum(col, 0), axis=1)  # [E, N]
        stay = service_steps(tau_req * np.float32(self.time_scale), self.cfg)  # [E, N]
        left = self._start + stay - step[:, None]
        return np.where(in_service, np.maximum(left, 0), 0).astype(np.int64)


def eta_costs(
    obs: dict[str, torch.Tensor], config: ScenarioConfig, left: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """ETA matrices of a batch for :func:`assign_batch` (module docstring: the rule).

    ``left [E, N]``: steps until each agent is free (:class:`ServiceClock`). Returns
    ``(cost [E, N, A], agents [E, N])``: ``ETA_ij`` in seconds, ``inf`` for forbidden pairs
    (task in service or not open, agent grounded when ``config.ground_when_empty``, or
    ``ETA_ij > tau_rem_j``); ``agents`` marks the agents that may be matched.
    """
    every = np.ones(obs["agent"].shape[:2], dtype=bool)  # [E, N] every agent, in service too
    agent, feats, agents, tasks, dist = pair_distances(obs, config, every)
    ready = left.astype(np.float64) * config.dt  # [E, N] s until free
    eta = ready[:, :, None] + travel_time(dist, config.v_max, config.a_max)  # [E, N, A] s
    remaining = feats[..., 3] * np.float32(max(config.deadline_max, config.service_max))
    allowed = agents[:, :, None] & tasks[:, None] & (eta <= remaining[:, None])
    return np.where(allowed, eta, np.inf), agents


class HungarianETAPolicy(Policy):
    """Every step, the min-ETA matching of all agents (in service too) to the open tasks.

    Module docstring: the rule. After each :meth:`act`, ``reserved [E, N]`` holds the
    column reserved by each agent in service (-1 none), for diagnostics and tests.
    """

    name = "hungarian-eta"
    mode = "global"
    description = "HA every step over all agents, in service ones available when done (ETA)"

    def __init__(self, config: ScenarioConfig) -> None:
        super().__init__(config)
        self.clock = ServiceClock(config)
        self.reserved = np.zeros((0, config.num_agents), dtype=np.int64)

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        self.clock.reset()

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        left = self.clock.update(obs)  # [E, N] steps
        in_service = obs["in_service"].numpy()  # [E, N]
        cost, agents = eta_costs(obs, self.cfg, left)
        pick = assign_batch(cost)  # [E, N] column or -1
        out = np.where(agents & (pick >= 0), pick, RELEASE)
        out = np.where(in_service, KEEP, out)  # in service: keep it; its match is reserved
        self.reserved = np.where(in_service, pick, -1)
        return torch.from_numpy(out.astype(np.int64))

"""The strongest decentralised allocators we ship (ours): ``least-cost-reach-cover`` and
``auction-cover``, a decentralised approximation of the joint matching (``match``).

Both are ``mode = "local"`` (eq. 3's actions, no re-targeting) and read only each agent's
own observation, what it hears and what it knew before the mission:

- ``least-cost-reach-cover``: ``least-cost-reach``, whose idle agents fly to their lattice
  station (:class:`~stagrl.policies.coverage.IdlePositioning`, ``lattice``: a point fixed
  before the mission from the start positions, as the homes are) instead of home.
- ``auction-cover``: each step a bounded consensus auction (CBAA,
  :func:`~stagrl.policies.cbba.cbaa`) over the comm graph (agents within ``comm_radius``,
  ``rounds`` one-hop exchanges), in which the agents *in service* bid too, as
  ``match`` counts them: from the time their service ends, at their site. Agent i's bid on
  a slot of its observation (own slots and relayed ones within ``reach``, those
  ``least-cost-reach`` allows) is minus ``least-cost-reach``'s cost with the ETA
  ``r_i + flight_time(d)`` (``r_i``: its own service time left, :class:`OwnServiceClock`),
  less :data:`~stagrl.policies.matching.FINISH_PENALTY` when the service would not end
  before the horizon; slots with negative slack get no bid. A travelling agent announces
  its target with a bid above every other (it keeps it, eq. 3). A free agent that still
  wins a task after the last round commits to it; an agent in service that wins one
  *reserves* it (its neighbours that hear the result leave it; the env ignores its
  action); the others idle at their station.

What crosses between agents is the auction's messages (task id, best bid, winner) between
agents within ``comm_radius``; the env's positions decide only who hears whom, as in
``cbba``. Conflicts (two agents keeping one task) remain only between agents more than
``rounds`` hops apart that both see a task.
"""

from __future__ import annotations

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env.rules import Kinematics, slack_seconds, slot_flight_seconds
from stagrl.policies.cbba import KEEP_BID, cbaa
from stagrl.policies.clairvoyant import service_steps
from stagrl.policies.coverage import IdlePositioning
from stagrl.policies.greedy import LeastCostReachPolicy
from stagrl.policies.matching import FINISH_PENALTY


def _check_cover(name: str, cover: str) -> str:
    if cover not in ("home", "lattice"):
        raise ValueError(
            f"{name}: cover must be 'home' or 'lattice' (the observation carries no "
            f"neighbour positions for the centralised schemes), got {cover!r}"
        )
    return cover


class LeastCostReachCoverPolicy(LeastCostReachPolicy):
    """``least-cost-reach`` whose idle agents wait at their lattice station (module
    docstring). Options as ``least-cost-reach`` plus ``cover`` (``lattice``, default, or
    ``home``: ``least-cost-reach`` itself)."""

    name = "least-cost-reach-cover"
    mode = "local"
    description = "least-cost-reach + idle agents at their lattice station"
    supports = LeastCostReachPolicy.supports

    def __init__(
        self,
        config: ScenarioConfig,
        reach: float = 600.0,
        flight_weight: float = 2.0,
        cover: str = "lattice",
    ) -> None:
        super().__init__(config, reach, flight_weight)
        self.cover = IdlePositioning(config, _check_cover(self.name, cover))

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        super().reset(num_envs, seeds)
        self.cover.reset()

    def act(self, obs: dict[str, torch.Tensor]):
        actions = super().act(obs)  # [E, N]
        if self.cover.scheme == "home":
            return actions
        return actions, self.cover.points(obs)  # [E, N], [E, N, 2]


class OwnServiceClock:
    """Each agent's own service time left, from its own observations only (ours).

    An agent remembers ``tau_req`` of the task it commits to (from the slot it picks, or
    its target's slot while it flies there) and the step it is first seen in service for
    it; it is free ``service_steps(tau_req)`` steps later (the env's completion rule). An
    agent in service for a task it never saw is taken to need ``service_max`` (the
    conservative estimate)."""

    def __init__(self, config: ScenarioConfig) -> None:
        self.cfg = config
        self.time_scale = max(config.deadline_max, config.service_max)
        self.reset()

    def reset(self) -> None:
        self._task = self._start = self._req_task = self._req = None

    def _step(self, obs: dict[str, torch.Tensor]) -> np.ndarray:
        """``[E, N]`` the step each agent's clock reads (from its own ``time_left``)."""
        elapsed = self.cfg.horizon * self.cfg.dt - obs["time_left"].numpy() * self.time_scale
        return np.rint(elapsed / self.cfg.dt).astype(np.int64)

    def note(self, task: np.ndarray, tau_req: np.ndarray, where: np.ndarray) -> None:
        """Remember ``tau_req [E, N]`` (s) of task ``task [E, N]`` where ``where [E, N]``."""
        self._req_task = np.where(where, task, self._req_task)
        self._req = np.where(where, tau_req, self._req)

    def update(self, obs: dict[str, torch.Tensor]) -> np.ndarray:
        """``[E, N]`` int64 steps until each agent is free (0 when not in service)."""
        in_service = obs["in_service"].numpy()  # [E, N]
        target = obs["target"].numpy()  # [E, N]
        step = self._step(obs)  # [E, N]
        if self._start is None or self._start.shape != target.shape:
            self._task = np.full(target.shape, -1, dtype=np.int64)
            self._start = np.full(target.shape, -1, dtype=np.int64)
            self._req_task = np.full(target.shape, -1, dtype=np.int64)
            self._req = np.zeros(target.shape, dtype=np.float64)
        # the target's slot, while it is still observed: its tau_req (eq. 11 feature 2)
        ids = obs["task_id"].numpy()  # [E, N, K]
        if ids.shape[-1]:
            seen = (ids == target[..., None]) & (target >= 0)[..., None]  # [E, N, K]
            req = obs["tasks"][..., 2].numpy() * self.time_scale  # [E, N, K] s
            self.note(target, (req * seen).sum(-1), seen.any(-1))
        task = np.where(in_service, target, -1)
        new = in_service & (task != self._task)
        self._start = np.where(new, step, np.where(in_service, self._start, -1))
        self._task = task
        known = self._req_task == target
        tau_req = np.where(known, self._req, float(self.cfg.service_max))
        left = self._start + service_steps(tau_req, self.cfg) - step
        return np.where(in_service, np.maximum(left, 0), 0).astype(np.int64)


class AuctionCoverPolicy(LeastCostReachPolicy):
    """The consensus auction of free and in-service agents (module docstring).

    Options: ``reach`` and ``flight_weight`` as ``least-cost-reach``; ``rounds`` (default
    3): one-hop exchanges per step; ``comm_radius`` (m, default the scenario's, 800);
    ``cover`` (``lattice``, default, or ``home``). After each :meth:`act`, ``held [E, N]``
    holds the task id each agent believes it wins (-1 none), for tests."""

    name = "auction-cover"
    mode = "local"
    cost = 3.0
    description = "consensus auction of free and in-service agents, least-cost bids + lattice"
    # its auction's messages assume a perfect channel within comm_radius: no lossy radio
    supports = frozenset({"speed_classes", "task_types"})

    def __init__(
        self,
        config: ScenarioConfig,
        reach: float = 600.0,
        flight_weight: float = 2.0,
        rounds: int = 3,
        comm_radius: float | None = None,
        cover: str = "lattice",
    ) -> None:
        super().__init__(config, reach, flight_weight)
        if not isinstance(rounds, int) or isinstance(rounds, bool) or rounds <= 0:
            raise ValueError(f"{self.name}: rounds must be a positive integer, got {rounds!r}")
        comm_radius = config.comm_radius if comm_radius is None else comm_radius
        if isinstance(comm_radius, bool) or not isinstance(comm_radius, int | float):
            raise ValueError(f"{self.name}: comm_radius must be metres > 0, got {comm_radius!r}")
        if not comm_radius > 0:
            raise ValueError(f"{self.name}: comm_radius must be metres > 0, got {comm_radius!r}")
        self.rounds = rounds
        self.comm_radius = float(comm_radius)
        self.cover = IdlePositioning(config, _check_cover(self.name, cover))
        self.clock = OwnServiceClock(config)
        self.held = torch.zeros((0, config.num_agents), dtype=torch.long)

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        super().reset(num_envs, seeds)
        self.cover.reset()
        self.clock.reset()

    def bids(self, obs: dict[str, torch.Tensor], left: np.ndarray) -> torch.Tensor:
        """``[E, N, K]`` each agent's bid on each of its slots (``-inf``: no bid), from its
        own observation and ``left [E, N]`` (its own steps of service left)."""
        kin = Kinematics.of(self.cfg, obs)  # each agent's own speed class, when any
        ready = torch.from_numpy(left.astype(np.float32) * self.cfg.dt)  # [E, N] s
        eta = slot_flight_seconds(obs["edges"], kin) + ready.unsqueeze(-1)  # [E, N, K] s
        slack = slack_seconds(obs["tasks"], obs["edges"], kin, eta)  # [E, N, K]
        cost = slack + self.flight_weight * eta  # slot_cost with the ETA
        late = eta + obs["tasks"][..., 2] * kin.time_scale > (
            obs["time_left"].unsqueeze(-1) * kin.time_scale
        )
        cost = cost + FINISH_PENALTY * late
        bidder = obs["free"] | obs["in_service"]  # [E, N]; travelling agents hold
        ok = self.allowed(obs) & (slack >= 0) & bidder.unsqueeze(-1)
        return torch.where(ok, -cost, -torch.inf)

    def adjacency(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[E, N, N]`` who hears whom: agents within ``comm_radius`` (the channel)."""
        pos = obs["agent"][..., :2] * self.cfg.world_size  # [E, N, 2] m
        return torch.cdist(pos, pos) <= self.comm_radius

    def act(self, obs: dict[str, torch.Tensor]):
        ids, mask = obs["task_id"], obs["task_mask"]  # [E, N, K]
        e, n, k = ids.shape
        left = self.clock.update(obs)  # [E, N] steps
        actions = torch.zeros((e, n), dtype=torch.long)
        held = torch.full((e, n), -1, dtype=torch.long)
        if k and bool(mask.any()):
            slot_bid = self.bids(obs, left)  # [E, N, K]
            # auction columns: the task ids (messages name tasks by id); column w: sink
            target = obs["target"]  # [E, N]
            travelling = (target >= 0) & ~obs["in_service"] & ~obs["free"]
            width = int(max(int(ids.max()), int(target.max()))) + 2
            col = torch.where(mask & torch.isfinite(slot_bid), ids, width - 1)  # [E, N, K]
            bids = torch.full((e, n, width), -torch.inf)  # [E, N, W]
            bids.scatter_(2, col, slot_bid)  # ids are distinct within an agent's slots
            keep = torch.where(travelling, target, width - 1).unsqueeze(-1)  # [E, N, 1]
            bids.scatter_(2, keep, torch.full(keep.shape, KEEP_BID))
            bids[..., width - 1] = -torch.inf
            held, _ = cbaa(bids, self.adjacency(obs), self.rounds)  # [E, N] task id or -1
            match = (ids == held.unsqueeze(-1)) & mask & (held >= 0).unsqueeze(-1)  # [E, N, K]
            won = match.any(-1) & obs["free"]
            actions = torch.where(won, match.to(torch.int8).argmax(-1) + 1, 0)
            # the slot it commits to: its tau_req, for its own service clock
            req = (obs["tasks"][..., 2] * self.clock.time_scale * match).sum(-1)  # [E, N]
            self.clock.note(held.numpy(), req.double().numpy(), won.numpy())
        self.held = held
        if self.cover.scheme == "home":
            return actions
        return actions, self.cover.points(obs)  # [E, N], [E, N, 2]

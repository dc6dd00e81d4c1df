"""Idle positioning (ours, not in the paper): where an allocator sends its idle agents.

In the paper an idle agent flies back to its start position (``"home"``, the patrol
behaviour of eq. 3's action 0): the starts are random, so idle agents crowd where they
happened to start. A coverage scheme gives each idle agent a point in metres instead (the
``waypoint [E, N, 2]`` of :meth:`SwarmEnv.step` / :meth:`SwarmEnv.step_global`; NaN keeps
home), so that the next task, wherever it appears, finds an agent nearer. Schemes:

============  ==================================================  ===========================
scheme        idle agent i flies to                               what it reads
============  ==================================================  ===========================
``home``      its start position (the paper; every paper          nothing (NaN points)
              baseline keeps it)
``lattice``   its *station*: a point of the ``rows x cols``       its own station, fixed
              lattice of cell centres (:func:`lattice_points`),   before the mission from the
              assigned once, before the mission, by the           start positions (as the
              min-distance matching of the start positions to     homes are): decentralised
              the points
``rebalance`` each step the idle agents are matched (min total    every idle agent's position
              distance) to the lattice points whose cell no busy  and every busy agent's
              agent's task lies in                                target: centralised
``lloyd``     one Lloyd step: the centroid of its Voronoi cell    every agent's position:
              among all agents (busy ones hold their cells), on   centralised
              a ``grid x grid`` raster of the world
============  ==================================================  ===========================

The observation carries no neighbour positions (only their intent, ``obs["claims"]``), so a
decentralised allocator can use ``home`` or ``lattice`` only; ``rebalance`` and ``lloyd``
need every agent's position and are for centralised (``mode = "global"``) allocators.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.policies.hungarian import assign_batch

SCHEMES = ("home", "lattice", "rebalance", "lloyd")
CENTRALISED = frozenset({"rebalance", "lloyd"})


def lattice_shape(count: int) -> tuple[int, int]:
    """``(rows, cols)`` of the most square lattice with at least ``count`` cells
    (30 -> 5 x 6)."""
    if not isinstance(count, int) or count <= 0:
        raise ValueError(f"lattice needs a positive number of points, got {count!r}")
    cols = math.ceil(math.sqrt(count))
    return math.ceil(count / cols), cols


def lattice_points(world_size: float, rows: int, cols: int) -> np.ndarray:
    """``[rows * cols, 2]`` float32 cell centres (m) of a ``rows x cols`` lattice over the
    square world ``[0, world_size]^2``, row-major from the corner at the origin."""
    ys = (np.arange(rows) + 0.5) * (world_size / rows)
    xs = (np.arange(cols) + 0.5) * (world_size / cols)
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)


def _distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[E, I, J]`` Euclidean distances between ``a [E, I, 2]`` and ``b [E, J, 2]``."""
    return np.sqrt(((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(-1))


class IdlePositioning:
    """One coverage scheme (module docstring), stateful over an episode batch.

    :meth:`points` returns ``[E, N, 2]`` float32 points in metres for every agent (NaN:
    home); the env applies a point only to agents left idle by the step. Call
    :meth:`reset` after each ``env.reset()``; ``lattice`` fixes its stations at the first
    call after it (the start positions).
    """

    def __init__(self, config: ScenarioConfig, scheme: str = "lattice", grid: int = 25) -> None:
        if scheme not in SCHEMES:
            raise ValueError(
                f"idle positioning must be one of {', '.join(SCHEMES)}, got {scheme!r}"
            )
        if not isinstance(grid, int) or isinstance(grid, bool) or grid < 2:
            raise ValueError(f"lloyd grid must be an integer >= 2, got {grid!r}")
        self.cfg = config
        self.scheme = scheme
        self.centralised = scheme in CENTRALISED
        rows, cols = lattice_shape(config.num_agents)
        self.lattice = lattice_points(config.world_size, rows, cols)  # [P, 2] m
        self.cell = np.array([config.world_size / cols, config.world_size / rows])  # [2] m
        self.shape = (rows, cols)
        centres = (np.arange(grid) + 0.5) * (config.world_size / grid)
        gy, gx = np.meshgrid(centres, centres, indexing="ij")
        self.raster = np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)  # [G, 2] m
        self.stations: np.ndarray | None = None  # [E, N, 2] m (lattice)

    def reset(self) -> None:
        self.stations = None

    def station_of(self, start: np.ndarray) -> np.ndarray:
        """``[E, N, 2]`` each agent's station: the min-distance matching of the start
        positions ``start [E, N, 2]`` (m) to the lattice points."""
        e = start.shape[0]
        points = np.broadcast_to(self.lattice, (e, *self.lattice.shape))  # [E, P, 2]
        pick = assign_batch(_distances(start, points))  # [E, N]; P >= N: every agent placed
        return self.lattice[np.maximum(pick, 0)]

    def points(self, obs: dict[str, torch.Tensor], idle: np.ndarray | None = None) -> torch.Tensor:
        """``[E, N, 2]`` float32 point of each agent (NaN = home) for this step. ``idle
        [E, N]`` (centralised schemes): the agents the allocator leaves idle this step
        (default: those with no target in ``obs``)."""
        agent = obs["agent"]  # [E, N, 6]
        e, n = agent.shape[:2]
        if self.scheme == "home":
            return torch.full((e, n, 2), float("nan"))
        pos = agent[..., :2].numpy() * np.float32(self.cfg.world_size)  # [E, N, 2] m
        if self.scheme == "lattice":
            if self.stations is None or self.stations.shape[0] != e:
                self.stations = self.station_of(pos)
            return torch.from_numpy(np.ascontiguousarray(self.stations, dtype=np.float32))
        if idle is None:
            idle = (obs["target"] < 0).numpy()  # [E, N]: no task (the ones a point moves)
        if self.scheme == "rebalance":
            return torch.from_numpy(self._rebalance(obs, pos, idle))
        return torch.from_numpy(self._lloyd(pos, idle))

    def _rebalance(self, obs, pos: np.ndarray, idle: np.ndarray) -> np.ndarray:
        """Idle agents matched to the lattice points no busy agent's task covers."""
        e, n = idle.shape
        rows, cols = self.shape
        lattice = np.broadcast_to(self.lattice, (e, *self.lattice.shape))  # [E, P, 2]
        # the cell of each busy agent's task (its target's site)
        tpos = self._target_positions(obs)  # [E, N, 2] m (NaN: no target)
        busy = ~idle & ~np.isnan(tpos[..., 0])  # [E, N]
        cx = np.clip((np.nan_to_num(tpos[..., 0]) // self.cell[0]).astype(np.int64), 0, cols - 1)
        cy = np.clip((np.nan_to_num(tpos[..., 1]) // self.cell[1]).astype(np.int64), 0, rows - 1)
        covered = np.zeros((e, rows * cols + 1), dtype=bool)  # last column: sink
        covered[np.arange(e)[:, None], np.where(busy, cy * cols + cx, rows * cols)] = True
        covered = covered[:, :-1]  # [E, P]
        cost = _distances(pos, lattice)  # [E, N, P]
        cost = np.where(idle[:, :, None] & ~covered[:, None, :], cost, np.inf)
        pick = assign_batch(cost)  # [E, N]
        out = np.full((e, n, 2), np.nan, dtype=np.float32)
        got = pick >= 0
        out[got] = self.lattice[pick[got]]
        return out

    def _lloyd(self, pos: np.ndarray, idle: np.ndarray) -> np.ndarray:
        """One Lloyd step: each idle agent's point is the centroid of its Voronoi cell
        (raster cells nearest to it among all agents)."""
        e, n = idle.shape
        raster = np.broadcast_to(self.raster, (e, *self.raster.shape))  # [E, G, 2]
        owner = _distances(raster, pos).argmin(-1)  # [E, G] nearest agent of each cell
        onehot = owner[:, :, None] == np.arange(n)[None, None, :]  # [E, G, N]
        count = onehot.sum(1)  # [E, N]
        total = np.einsum("egn,egc->enc", onehot.astype(np.float32), raster)  # [E, N, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            centroid = total / count[..., None]
        centroid = np.where(count[..., None] > 0, centroid, pos)  # an empty cell: stay
        return np.where(idle[..., None], centroid, np.nan).astype(np.float32)

    def _target_positions(self, obs) -> np.ndarray:
        """``[E, N, 2]`` the site (m) of each agent's target (NaN: no target), read from
        ``obs["global_tasks"]`` (centralised schemes only)."""
        col = obs["global_target"].numpy()  # [E, N]
        feats = obs["global_tasks"].numpy()  # [E, A, 6]
        e, n = col.shape
        if feats.shape[1] == 0:
            return np.full((e, n, 2), np.nan, dtype=np.float32)
        xy = np.take_along_axis(feats[..., :2], np.maximum(col, 0)[..., None], axis=1)
        xy = xy * np.float32(self.cfg.world_size)  # [E, N, 2] m
        return np.where((col >= 0)[..., None], xy, np.nan).astype(np.float32)

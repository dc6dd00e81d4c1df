"""The lossy radio (ours, docs/scenario.md, *Lossy radio*): which agent-to-agent messages
arrive, and when.

Every step s each agent broadcasts one message (its position and target: the intent that
``obs["claims"]`` reads; its observed tasks: what the relay passes on). Agent i receives
agent j's message of step s when j is within ``comm_radius`` of i at step s and the
message is not lost: it is lost when ``u(seed, s, i, j) < radio_loss``, with ``u`` a
counter-based uniform draw (a splitmix64 hash of the episode's seed, the step and the
link), so a seed fixes every drop whatever the batch and no draw depends on another. Intent
messages arrive ``radio_latency`` steps after they are sent; relay messages arrive in
their own step (latency is not modelled for the relay).

The radio works on ``[E, N, N]`` link matrices (receiver, sender): it is meant for fleets
of up to a few hundred agents.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from stagrl.env._backend import _use_kernels

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64 arrays (wrapping arithmetic)."""
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


def _step_hash(seeds: list[int], step: int) -> np.ndarray:
    """``[E]`` uint64: the hash of each episode's seed and the step."""
    with np.errstate(over="ignore"):
        s = np.asarray(seeds, dtype=np.int64).astype(np.uint64)  # [E]
        return _mix(_mix(s * _GAMMA + _GAMMA) ^ np.uint64(step))


def _pair_hash(n: int) -> np.ndarray:
    """``[N, N]`` uint64: the hash of each ordered pair (receiver, sender)."""
    with np.errstate(over="ignore"):
        idx = np.arange(n, dtype=np.uint64)
        return _mix(((idx[:, None] << np.uint64(32)) | idx[None, :]) + _GAMMA)


def uniforms(seeds: list[int], step: int, n: int) -> np.ndarray:
    """``[E, N, N]`` float64 in [0, 1): the draw of the message that receiver i gets from
    sender j at ``step`` in the episode of each seed (a pure function of the four)."""
    with np.errstate(over="ignore"):
        h = _mix(_step_hash(seeds, step)[:, None, None] ^ _pair_hash(n)[None])  # [E, N, N]
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 2.0**53)


def in_range(pos: torch.Tensor, comm_radius: float) -> torch.Tensor:
    """``[E, N, N]`` bool: j != i is within ``comm_radius`` of i (the float32 test of the
    claims' torch reference, ``star_graphs._reach`` at one hop)."""
    n = pos.shape[1]
    dx = pos[:, :, None, 0] - pos[:, None, :, 0]  # [E, N, N]
    dy = pos[:, :, None, 1] - pos[:, None, :, 1]
    return (dx * dx + dy * dy <= comm_radius * comm_radius) & ~torch.eye(n, dtype=torch.bool)


def reach_over(link: torch.Tensor, hops: int) -> torch.Tensor:
    """``[E, N, N]`` bool: i receives j's message over at most ``hops`` links of ``link``
    (receiver, sender), each relaying agent passing on what it received."""
    n = link.shape[1]
    one = link.float()
    reach = one
    for _ in range(hops - 1):
        reach = ((reach + reach @ one) > 0).float()
    return (reach > 0) & ~torch.eye(n, dtype=torch.bool)


class Radio:
    """The messages of a batch of episodes: each step's delivered links, and (latency) the
    intent messages in flight. ``push`` the state at each step, then read ``intent`` (what
    arrives now) and ``link`` (this step's delivered links, for the relay)."""

    def __init__(
        self, loss: float, latency: int, comm_radius: float, backend: str = "auto"
    ) -> None:
        self.loss, self.latency, self.comm_radius = float(loss), int(latency), comm_radius
        self.backend = backend  # numba: one kernel for the links; torch: the forms below
        self.seeds: list[int] = []
        self._pairs = np.zeros((0, 0), dtype=np.uint64)
        self.sent: deque = deque(maxlen=self.latency + 1)
        self.link = torch.zeros(0, 0, 0, dtype=torch.bool)

    def reset(self, seeds: list[int]) -> None:
        self.seeds = list(seeds)
        self.sent.clear()

    def delivered(self, step: int, n: int) -> torch.Tensor:
        """``[E, N, N]`` bool: the messages of ``step`` that are not lost (receiver, sender)."""
        if not self.loss:
            return torch.ones(len(self.seeds), n, n, dtype=torch.bool)
        return torch.from_numpy(uniforms(self.seeds, step, n) >= self.loss)

    def push(self, step: int, pos, target, target_dist) -> None:
        """Broadcast the agents' intent of ``step`` (positions ``[E, N, 2]`` m, targets
        ``[E, N]``, distances to them ``[E, N]`` m)."""
        e, n = pos.shape[:2]
        if _use_kernels(self.backend):
            from stagrl.env import _fleet_kernels

            if self._pairs.shape[0] != n:
                self._pairs = _pair_hash(n)
            self.link = torch.empty(e, n, n, dtype=torch.bool)
            r2 = np.float32(self.comm_radius * self.comm_radius)  # torch compares in float32
            _fleet_kernels.radio_links(
                pos.contiguous().numpy(), _step_hash(self.seeds, step), self._pairs, r2,
                self.loss, self.link.numpy(),
            )  # fmt: skip
        else:
            self.link = in_range(pos, self.comm_radius) & self.delivered(step, n)  # [E, N, N]
        self.sent.append((pos.clone(), target.clone(), target_dist.clone(), self.link))

    def intent(self) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        """``((pos, target, target_dist), link)``: the intent messages that arrive now, those
        sent ``latency`` steps ago, and who receives whose; nobody hears anything before the
        first of them arrives."""
        if len(self.sent) <= self.latency:
            pos, target, dist, link = self.sent[-1]
            return (pos, target, dist), torch.zeros_like(link)
        pos, target, dist, link = self.sent[0]
        return (pos, target, dist), link

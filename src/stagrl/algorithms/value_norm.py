"""The running return normaliser of the PPO critics (MAPPO's value normalisation)."""

from __future__ import annotations

import math
from typing import Any

from torch import Tensor


class ValueNormalizer:
    """Running mean and variance of the returns (all seen so far, parallel-merge formula).
    The critic learns ``(R - mean) / std``; rollout values are mapped back with
    :meth:`denormalize` before GAE."""

    def __init__(self, enabled: bool = True, eps: float = 1e-5) -> None:
        self.enabled = enabled
        self.eps = eps
        self.mean = 0.0
        self.var = 1.0
        self.count = 0.0

    def update(self, x: Tensor) -> None:
        if not self.enabled or x.numel() == 0:
            return
        x = x.detach().double()
        n, mean, var = float(x.numel()), float(x.mean()), float(x.var(unbiased=False))
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta**2 * self.count * n / total
        self.mean += delta * n / total
        self.var = m2 / total
        self.count = total

    @property
    def std(self) -> float:
        return math.sqrt(self.var + self.eps) if self.enabled and self.count else 1.0

    def normalize(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std if self.enabled and self.count else x

    def denormalize(self, x: Tensor) -> Tensor:
        return x * self.std + self.mean if self.enabled and self.count else x

    def state_dict(self) -> dict[str, float | bool]:
        return {"enabled": self.enabled, "mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.enabled = bool(state["enabled"])
        self.mean, self.var, self.count = (float(state[k]) for k in ("mean", "var", "count"))

"""Which backend computes a step: the optional numba kernels (``_kernels``,
``_neighbours``) or the torch reference, and the kernels' reusable work buffers."""

from __future__ import annotations

import math
import os

import numpy as np
import torch

try:  # the compiled kernels are optional: torch computes the same observation
    if os.environ.get("STAGRL_NO_NUMBA"):
        raise ImportError("disabled by STAGRL_NO_NUMBA")
    from stagrl.env import _kernels, _neighbours
except ImportError:  # pragma: no cover - depends on the installation
    _kernels = _neighbours = None


def _use_kernels(backend: str) -> bool:
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
    if backend == "numba" and _kernels is None:
        raise ValueError("backend 'numba' needs the numba package")
    return backend == "numba" or (backend == "auto" and _kernels is not None)


_WORK: dict[str, np.ndarray] = {}


def _arrays(*tensors: torch.Tensor) -> list:
    """The kernels' numpy views of ``tensors`` (made contiguous where they are not)."""
    return [t.contiguous().numpy() for t in tensors]


def work_buffer(name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """A reusable work buffer of the kernels (no fresh allocation, and no page faults, every
    step), as the numpy array they take."""
    size = math.prod(shape)
    buf = _WORK.get(name)
    if buf is None or buf.size < size or buf.dtype != dtype:
        buf = _WORK[name] = np.empty(max(size, 1), dtype=dtype)
    return buf[:size].reshape(shape)


def _sq(radius: float) -> float:
    """``radius**2`` as the kernels compute it (one float64 product)."""
    r = float(radius)
    return r * r

"""Uniform spatial grids for the neighbourhood kernels (``_neighbours``): a grid's
geometry over a point set, a counting sort of the points by cell, the 3 x 3 cells around a
query, and the (distance, column) sort keys of the lists built from them.

A grid's cell is a little wider than the radius it serves (:data:`MARGIN`), so every point
within the radius of a query lies in the 3 x 3 cells around it, and one whose float32
squared distance could round onto the radius does too.
"""

from __future__ import annotations

import numpy as np
from numba import njit

MARGIN = 1.01  # cell side / radius: float32 rounding cannot reach past the 3 x 3 cells
SMALL_SORT = 32  # lists up to this long sort by insertion, longer ones by np.sort
SMALL_SET = 64  # point sets up to this size (or grids of <= 3 x 3 cells) skip the grid


@njit(cache=True)
def _geometry(xs, ys, n, radius, n_cells_max):  # pragma: no cover - compiled
    """``(lo_x, lo_y, cell, g)`` of a g x g grid over the points ``xs[:n]``, ``ys[:n]``:
    cell side at least ``MARGIN * radius``, and at most ``n_cells_max`` cells (wider
    cells when the points are sparse)."""
    lo_x, lo_y, hi_x, hi_y = np.inf, np.inf, -np.inf, -np.inf
    for p in range(n):
        lo_x = min(lo_x, np.float64(xs[p]))
        hi_x = max(hi_x, np.float64(xs[p]))
        lo_y = min(lo_y, np.float64(ys[p]))
        hi_y = max(hi_y, np.float64(ys[p]))
    if n == 0:
        return 0.0, 0.0, 1.0, 1
    span = max(hi_x - lo_x, hi_y - lo_y)
    cell = MARGIN * radius + 1e-3
    g = int(span / cell) + 1
    side = max(int(np.sqrt(n_cells_max)), 1)  # g * g <= n_cells_max
    if g > side:
        g = side
        cell = max(cell, span / g * (1.0 + 1e-9) + 1e-6)
    return lo_x, lo_y, cell, g


@njit(cache=True)
def _bin(xs, ys, n, lo_x, lo_y, cell, g, start, items, key):  # pragma: no cover - compiled
    """Counting sort of the points ``[:n]`` by cell: cell c holds ``items[start[c]:
    start[c + 1]]`` in index order. ``start [g*g + 1]``, ``items``, ``key [n]``."""
    nc = g * g
    for c in range(nc + 1):
        start[c] = 0
    for p in range(n):
        cx = min(max(int(np.floor((xs[p] - lo_x) / cell)), 0), g - 1)
        cy = min(max(int(np.floor((ys[p] - lo_y) / cell)), 0), g - 1)
        key[p] = cy * g + cx
        start[key[p] + 1] += 1
    for c in range(nc):
        start[c + 1] += start[c]
    for p in range(n):
        c = key[p]
        items[start[c]] = p
        start[c] += 1
    for c in range(nc, 0, -1):  # start[c] now ends cell c: shift back
        start[c] = start[c - 1]
    start[0] = 0


@njit(cache=True, inline="always")
def _span(v, lo, cell, g):  # pragma: no cover - compiled
    """The cell range [a, b) within one cell of coordinate ``v`` (empty off the grid)."""
    c = int(np.floor((v - lo) / cell))
    return max(c - 1, 0), min(c + 2, g)


@njit(cache=True)
def _sort_keys(keys, n):  # pragma: no cover - compiled
    """Sorts ``keys[:n]`` (int64) ascending in place."""
    if n > SMALL_SORT:
        keys[:n] = np.sort(keys[:n])
        return
    for m in range(1, n):
        v = keys[m]
        j = m
        while j > 0 and keys[j - 1] > v:
            keys[j] = keys[j - 1]
            j -= 1
        keys[j] = v


@njit(cache=True, inline="always")
def _key(d2, col):  # pragma: no cover - compiled
    """(distance, column) as one int64 that orders the same: a non-negative float32's
    bits order as the float does."""
    return (np.int64(d2) << np.int64(32)) | np.int64(col)

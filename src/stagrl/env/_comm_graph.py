"""The comm graph's kernels: each agent's neighbour lists (CSR rows with float32 squared
distances, built once per observation) and the searches over them (breadth-first to h
hops, 64-bit rows for N <= 64, the free neighbours, reach tests) that the relayed lists
and the claims read."""

from __future__ import annotations

import numpy as np
from numba import njit

from stagrl.env._grid import SMALL_SET, _bin, _geometry, _span


@njit(cache=True)
def comm_graph(pos, r2, start, nbr, nbr_d2):  # pragma: no cover - compiled
    """The comm graph's neighbour lists: agent i of env e hears ``nbr[start[e, i]:start[e,
    i + 1]]`` (j != i with float32 squared distance ``nbr_d2 <= r2``; ``start [E, N + 1]``
    offsets into the flat ``nbr``, ``nbr_d2``). Returns the entries needed (plus N when a
    branch-free row found too little room): when that is more than ``nbr`` holds, the
    lists are incomplete and the caller calls again with larger buffers."""
    e_n, n_n = pos.shape[0], pos.shape[1]
    cap = nbr.shape[0]
    radius = np.sqrt(r2)
    cells = np.empty(4 * n_n + 18, dtype=np.int64)
    items = np.empty(n_n, dtype=np.int64)
    key = np.empty(n_n, dtype=np.int64)
    total = 0
    short = False  # a row was counted, not written (the branch-free pass needs N free)
    for e in range(e_n):
        xs, ys = pos[e, :, 0], pos[e, :, 1]
        lo_x, lo_y, cell, g = _geometry(xs, ys, n_n, radius, 4 * n_n + 16)
        small = g <= 3 or n_n <= SMALL_SET
        if not small:
            _bin(xs, ys, n_n, lo_x, lo_y, cell, g, cells, items, key)
        for i in range(n_n):
            start[e, i] = total
            px, py = xs[i], ys[i]
            if small and total + n_n <= cap:  # every agent, branch-free
                for j in range(n_n):
                    dx = px - xs[j]
                    dy = py - ys[j]
                    d2 = dx * dx + dy * dy
                    nbr[total] = j
                    nbr_d2[total] = d2
                    total += (d2 <= r2) & (j != i)
                continue
            if small:  # the buffers are full: count only
                short = True
                for j in range(n_n):
                    dx = px - xs[j]
                    dy = py - ys[j]
                    total += (dx * dx + dy * dy <= r2) & (j != i)
                continue
            ax, bx = _span(px, lo_x, cell, g)
            ay, by = _span(py, lo_y, cell, g)
            for cy in range(ay, by):
                for cx in range(ax, bx):
                    cc = cy * g + cx
                    for q in range(cells[cc], cells[cc + 1]):
                        j = items[q]
                        dx = px - xs[j]
                        dy = py - ys[j]
                        d2 = dx * dx + dy * dy
                        if d2 <= r2 and j != i:
                            if total < cap:
                                nbr[total] = j
                                nbr_d2[total] = d2
                            total += 1
        start[e, n_n] = total
    return total + n_n if short else total


@njit(cache=True)
def _search(e, i, hops, r2, start, nbr, nbr_d2, seen, queue):  # pragma: no cover - compiled
    """Breadth-first search of env e's comm graph from i up to ``hops`` hops over the
    edges with ``nbr_d2 <= r2``: the agents reached (i first) in ``queue[:tail]``, each
    marked ``seen[j] == i``; returns ``tail``. ``seen`` must not hold i on entry."""
    queue[0] = i
    seen[i] = i
    level_end = 1
    head = 0
    tail = 1
    for _ in range(hops):
        while head < level_end:
            a = queue[head]
            head += 1
            for q in range(start[e, a], start[e, a + 1]):
                b = nbr[q]
                if seen[b] != i and nbr_d2[q] <= r2:
                    seen[b] = i
                    queue[tail] = b
                    tail += 1
        level_end = tail
    return tail


@njit(cache=True)
def _link_words(e, n_n, r2, start, nbr, nbr_d2, link):  # pragma: no cover - compiled
    """``link[i]``: bit j set when j is i's neighbour in env e (edges ``nbr_d2 <= r2``), or
    j == i (N <= 64)."""
    one = np.uint64(1)
    for i in range(n_n):
        w = one << np.uint64(i)
        for q in range(start[e, i], start[e, i + 1]):
            w |= (one << np.uint64(nbr[q])) * np.uint64(nbr_d2[q] <= r2)
        link[i] = w


@njit(cache=True)
def _reach_word(i, n_n, hops, link):  # pragma: no cover - compiled
    """:func:`_search` for N <= 64 from the bit rows ``link``: bit j set for the agents j
    != i within ``hops`` hops of i."""
    one = np.uint64(1)
    cur = link[i]
    for _ in range(hops - 1):
        nxt = cur
        for j in range(n_n):
            if (cur >> np.uint64(j)) & one:
                nxt |= link[j]
        cur = nxt
    return cur & ~(one << np.uint64(i))


@njit(cache=True)
def _free_rows(e, n_n, target, r2, start, nbr, nbr_d2, fstart, fnbr):  # pragma: no cover
    """Each agent k's free neighbours in env e (edges ``nbr_d2 <= r2``, no target):
    ``fnbr[fstart[k]:fstart[k + 1]]``."""
    c = 0
    for k in range(n_n):
        fstart[k] = c
        for q in range(start[e, k], start[e, k + 1]):
            j = nbr[q]
            fnbr[c] = j
            c += (target[e, j] < 0) & (nbr_d2[q] <= r2)
    fstart[n_n] = c


@njit(cache=True, inline="always")
def _in_reach(e, i, j, r2, start, nbr, nbr_d2, seen):  # pragma: no cover - compiled
    """j != i is in the ball marked ``seen == i`` or a neighbour of it (symmetric edges
    ``nbr_d2 <= r2``: j's own row is searched)."""
    if j == i:
        return False
    if seen[j] == i:
        return True
    for q in range(start[e, j], start[e, j + 1]):
        if seen[nbr[q]] == i and nbr_d2[q] <= r2:
            return True
    return False

"""Compiled (numba) neighbourhood kernels in O(N k): uniform spatial grids for the
agent-task (R_obs) and agent-agent (comm_radius) neighbourhoods, the comm graph's
neighbour lists, and the local graphs, relayed lists and claims built from them.

A grid's cell is a little wider than the radius it serves (:data:`MARGIN`), so every point
within the radius of a query lies in the 3 x 3 cells around it, and one whose float32
squared distance could round onto the radius does too: the lists hold exactly the points
the all-pairs tests of the float32 squared distances select, and the orders are the same
(distance, then column or index), so the observations are those of the all-pairs kernels
to the bit (``tests/test_env_neighbours.py``). Cost per agent: the points in its 3 x 3
cells (a constant at a fixed density), not the whole fleet or task list.

The comm graph is built once per observation (:func:`comm_graph`: CSR rows of each agent's
neighbours with their float32 squared distances) and read by the relayed lists (its
neighbours, or a breadth-first search for ``relay_hops > 1``), the claims (the free agents
an agent hears) and the relayed claims (a search to ``relay_hops + 1`` hops).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from stagrl.env._claim_kernels import claims, relayed_claims  # noqa: F401  (re-exported)
from stagrl.env._comm_graph import _search, comm_graph  # noqa: F401  (comm_graph re-exported)
from stagrl.env._grid import (  # noqa: F401  (re-exported)
    MARGIN,
    SMALL_SET,
    SMALL_SORT,
    _bin,
    _geometry,
    _key,
    _sort_keys,
    _span,
)


@njit(cache=True)
def near_lists(pos, upos, ucount, radius, order, dist):  # pragma: no cover - compiled
    """Per (e, i): columns of the unserved tasks within ``radius`` (float32 squared
    distance ``<= radius**2``) in ``order[e, i, :c]``, nearest first, ties by column, and
    their squared distances in ``dist``; returns counts ``[E, N]``. Lists longer than the
    buffers' width are counted in full but written only up to it (the caller grows the
    buffers and calls again)."""
    e_n, n_n, cap = pos.shape[0], pos.shape[1], order.shape[2]
    counts = np.zeros((e_n, n_n), dtype=np.int64)
    r2 = radius * radius
    u_max = upos.shape[1]
    start = np.empty(4 * u_max + 18, dtype=np.int64)
    items = np.empty(u_max + 1, dtype=np.int64)
    key = np.empty(u_max + 1, dtype=np.int64)
    keys = np.empty(u_max + 1, dtype=np.int64)
    d2s = np.empty(1, dtype=np.float32)
    bits = d2s.view(np.int32)
    for e in range(e_n):
        uc = ucount[e]
        if uc == 0:
            continue
        ux, uy = upos[e, :, 0], upos[e, :, 1]
        lo_x, lo_y, cell, g = _geometry(ux, uy, uc, radius, 4 * uc + 16)
        small = g <= 3 or uc <= SMALL_SET
        if not small:
            _bin(ux, uy, uc, lo_x, lo_y, cell, g, start, items, key)
        for i in range(n_n):
            px, py = pos[e, i, 0], pos[e, i, 1]
            c = 0
            if small:  # every task, branch-free
                for u in range(uc):
                    dx = px - ux[u]
                    dy = py - uy[u]
                    d2s[0] = dx * dx + dy * dy
                    keys[c] = _key(bits[0], u)
                    c += d2s[0] <= r2
            else:  # the tasks in the 3 x 3 cells around the agent
                ax, bx = _span(px, lo_x, cell, g)
                ay, by = _span(py, lo_y, cell, g)
                for cy in range(ay, by):
                    for cx in range(ax, bx):
                        cc = cy * g + cx
                        for q in range(start[cc], start[cc + 1]):
                            u = items[q]
                            dx = px - ux[u]
                            dy = py - uy[u]
                            d2s[0] = dx * dx + dy * dy
                            keys[c] = _key(bits[0], u)
                            c += d2s[0] <= r2
            _sort_keys(keys, c)
            for m in range(min(c, cap)):
                u = keys[m] & 0xFFFFFFFF
                order[e, i, m] = u
                dx = px - ux[u]
                dy = py - uy[u]
                dist[e, i, m] = dx * dx + dy * dy
            counts[e, i] = c
    return counts


@njit(cache=True)
def relay_lists(
    pos, upos, ucount, counts, comm_r2, hops, order, dist, start, nbr, nbr_d2, stamp, seen, queue
):  # pragma: no cover - compiled
    """Relayed information (ours): append to each agent's own list ``order[e, i, :c]`` the
    tasks that the agents within ``hops`` hops of the comm graph (``comm_graph``; edges
    with squared distance ``<= comm_r2``) observe and i does not, nearest first (ties by
    column), with their squared distances from i in ``dist``; returns the new counts
    ``[E, N]`` (written up to the buffers' width, as :func:`near_lists`). Work buffers:
    ``stamp [U]``, ``seen [N]``, ``queue [N]``."""
    e_n, n_n, cap = pos.shape[0], pos.shape[1], order.shape[2]
    total = counts.copy()
    keys = np.empty(upos.shape[1] + 1, dtype=np.int64)
    d2s = np.empty(1, dtype=np.float32)
    bits = d2s.view(np.int32)
    for e in range(e_n):
        for u in range(ucount[e]):
            stamp[u] = -1
        for j in range(n_n):
            seen[j] = -1
        for i in range(n_n):
            if hops == 1:  # the neighbours themselves
                tail = 1
                for q in range(start[e, i], start[e, i + 1]):
                    queue[tail] = nbr[q]
                    tail += nbr_d2[q] <= comm_r2
            else:
                tail = _search(e, i, hops, comm_r2, start, nbr, nbr_d2, seen, queue)
            own = counts[e, i]
            for s in range(own):
                stamp[order[e, i, s]] = i
            nc = 0  # the tasks the others observe and i does not, each once (branch-free)
            px, py = pos[e, i, 0], pos[e, i, 1]
            for q in range(1, tail):
                j = queue[q]
                for s in range(counts[e, j]):
                    u = order[e, j, s]
                    dx = px - upos[e, u, 0]
                    dy = py - upos[e, u, 1]
                    d2s[0] = dx * dx + dy * dy
                    keys[nc] = _key(bits[0], u)
                    nc += stamp[u] != i
                    stamp[u] = i
            _sort_keys(keys, nc)
            for m in range(max(min(nc, cap - own), 0)):
                u = keys[m] & 0xFFFFFFFF
                order[e, i, own + m] = u
                dx = px - upos[e, u, 0]
                dy = py - upos[e, u, 1]
                dist[e, i, own + m] = dx * dx + dy * dy
            total[e, i] = own + nc
    return total

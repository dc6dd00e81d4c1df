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

from stagrl.env._kernels import _chain_claimants, _clear_claimants, _nearer_free, _write_claim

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


@njit(cache=True)
def claims(
    pos, target, target_dist, task_id, task_pos, slot_dist, comm_r2, obs_radius, graph, start,
    nbr, nbr_d2, head, nxt, heard, heard_pos, out,
):  # pragma: no cover - compiled  # fmt: skip
    """Neighbour intent per slot (``observation.claims``; the all-pairs form listed every
    free agent for every agent): ``out[e, i, s] = [claimed, lead, nearer_free]``, every
    entry written. The free agents i hears: with ``graph``, its comm-graph neighbours
    without a target (edges ``nbr_d2 <= comm_r2``); without, the free agents within
    ``comm_r2`` found in a grid of the free agents alone (every one of them when they are
    few). Claimants of each task are chained in ``head``/``nxt`` and heard when within
    ``comm_r2`` of i."""
    e_n, n_n, k_n = task_id.shape[0], task_id.shape[1], task_id.shape[2]
    hx, hy = heard_pos[0], heard_pos[1]
    fidx = np.empty(n_n, dtype=np.int64)  # the env's free agents and their positions
    fxs = np.empty(n_n, dtype=np.float32)
    fys = np.empty(n_n, dtype=np.float32)
    cells = np.empty(4 * n_n + 18, dtype=np.int64)
    items = np.empty(n_n, dtype=np.int64)
    key = np.empty(n_n, dtype=np.int64)
    radius = np.sqrt(comm_r2)
    nf, small, lo_x, lo_y, cell, g = 0, True, 0.0, 0.0, 1.0, 1
    for e in range(e_n):
        _chain_claimants(target, e, head, nxt)
        if not graph:
            nf = 0
            for j in range(n_n):  # branch-free
                fidx[nf] = j
                fxs[nf] = pos[e, j, 0]
                fys[nf] = pos[e, j, 1]
                nf += target[e, j] < 0
            lo_x, lo_y, cell, g = _geometry(fxs, fys, nf, radius, 4 * nf + 16)
            small = g <= 3 or nf <= SMALL_SET
            if not small:
                _bin(fxs, fys, nf, lo_x, lo_y, cell, g, cells, items, key)
        for i in range(n_n):
            c = 0  # the agent's slots (left-aligned); the whole row starts at zero
            for s in range(k_n):
                c += task_id[e, i, s] >= 0
                out[e, i, s, 0] = 0.0
                out[e, i, s, 1] = 0.0
                out[e, i, s, 2] = 0.0
            if c == 0:
                continue
            pix, piy = pos[e, i, 0], pos[e, i, 1]
            nh = 0  # the free agents i hears
            if graph:
                for q in range(start[e, i], start[e, i + 1]):
                    j = nbr[q]
                    if target[e, j] < 0 and nbr_d2[q] <= comm_r2:
                        heard[nh] = j
                        hx[nh] = pos[e, j, 0]
                        hy[nh] = pos[e, j, 1]
                        nh += 1
            elif small:  # every free agent, branch-free
                for f in range(nf):
                    dx = pix - fxs[f]
                    dy = piy - fys[f]
                    heard[nh] = fidx[f]
                    hx[nh] = fxs[f]
                    hy[nh] = fys[f]
                    nh += (dx * dx + dy * dy <= comm_r2) & (fidx[f] != i)
            else:  # the free agents in the 3 x 3 cells around i
                ax, bx = _span(pix, lo_x, cell, g)
                ay, by = _span(piy, lo_y, cell, g)
                for cy in range(ay, by):
                    for cx in range(ax, bx):
                        cc = cy * g + cx
                        for q in range(cells[cc], cells[cc + 1]):
                            f = items[q]
                            dx = pix - fxs[f]
                            dy = piy - fys[f]
                            heard[nh] = fidx[f]
                            hx[nh] = fxs[f]
                            hy[nh] = fys[f]
                            nh += (dx * dx + dy * dy <= comm_r2) & (fidx[f] != i)
            for s in range(c):
                t = task_id[e, i, s]
                j = head[t]
                if j >= 0:  # claimed: the nearest heard claimant's distance to its target
                    best = np.inf
                    while j >= 0:
                        if j != i:
                            dx = pix - pos[e, j, 0]
                            dy = piy - pos[e, j, 1]
                            if dx * dx + dy * dy <= comm_r2 and target_dist[e, j] < best:
                                best = target_dist[e, j]
                        j = nxt[j]
                    _write_claim(out, e, i, s, best, slot_dist, obs_radius)
                if nh:  # a heard free agent nearer to the task
                    px, py = task_pos[e, t, 0], task_pos[e, t, 1]
                    kx = pix - px
                    ky = piy - py
                    if _nearer_free(px, py, kx * kx + ky * ky, i, heard, hx, hy, nh):
                        out[e, i, s, 2] = 1.0
        _clear_claimants(target, e, head)


@njit(cache=True)
def relayed_claims(
    pos, target, target_dist, task_id, task_pos, slot_dist, relayed, hops, reach_r2,
    obs_radius, start, nbr, nbr_d2, head, nxt, far, far_pos, seen, queue, out,
):  # pragma: no cover - compiled  # fmt: skip
    """Relayed intent (``observation.relayed_claims``; the all-pairs form read an ``[E, N,
    N]`` reach matrix): rewrites ``out[e, i, s]`` (the :func:`claims` output) for every
    relayed slot, over the agents j != i within ``hops`` hops of the comm graph (edges
    ``nbr_d2 <= reach_r2``: a bit row per agent for N <= 64, else a breadth-first search
    from i to ``hops - 1`` hops marking the ball ``seen[j] == i``, whose neighbours
    complete the reach: the free ones from rows of free neighbours built once per env, a
    claimant by a look at its own row) instead of the heard ones. Own slots are left alone,
    and an agent without a relayed slot costs one pass over its row."""
    e_n, n_n, k_n = task_id.shape[0], task_id.shape[1], task_id.shape[2]
    fx, fy = far_pos[0], far_pos[1]
    link = np.empty(n_n, dtype=np.uint64)
    free = np.empty(n_n, dtype=np.int64)
    word = n_n <= 64
    fstart = np.empty(0 if word else n_n + 1, dtype=np.int64)
    fnbr = np.empty(0 if word else nbr.shape[0], dtype=np.int64)
    mark = np.full(n_n, -1, dtype=np.int64)
    one = np.uint64(1)
    bits = np.uint64(0)
    n_free = 0
    for e in range(e_n):
        chained = linked = False
        for j in range(n_n):
            seen[j] = -1
            mark[j] = -1
        for i in range(n_n):
            first = -1
            for s in range(k_n):
                if task_id[e, i, s] < 0:
                    break
                if relayed[e, i, s]:
                    first = s
                    break
            if first < 0:
                continue
            if not chained:  # claimants of each task, once per env with a relayed slot
                _chain_claimants(target, e, head, nxt)
                chained = True
            nf = 0  # the free agents within reach of i
            if word:  # one 64-bit row per agent: each hop ORs the rows reached
                if not linked:  # the rows and the env's free agents, once per env
                    _link_words(e, n_n, reach_r2, start, nbr, nbr_d2, link)
                    n_free = 0
                    for j in range(n_n):
                        free[n_free] = j
                        n_free += target[e, j] < 0
                    linked = True
                bits = _reach_word(i, n_n, hops, link)
                for f in range(n_free):  # branch-free
                    j = free[f]
                    far[nf] = j
                    fx[nf] = pos[e, j, 0]
                    fy[nf] = pos[e, j, 1]
                    nf += ((bits >> np.uint64(j)) & one) != 0
            else:  # the ball B within hops - 1 of i; the reach is B and B's neighbours
                if not linked:  # each agent's free neighbours, once per env
                    _free_rows(e, n_n, target, reach_r2, start, nbr, nbr_d2, fstart, fnbr)
                    linked = True
                tail = _search(e, i, hops - 1, reach_r2, start, nbr, nbr_d2, seen, queue)
                mark[i] = i
                for q in range(tail):
                    k = queue[q]
                    if k != i and target[e, k] < 0 and mark[k] != i:
                        mark[k] = i
                        far[nf] = k
                        nf += 1
                    for f in range(fstart[k], fstart[k + 1]):
                        j = fnbr[f]
                        if mark[j] != i:
                            mark[j] = i
                            far[nf] = j
                            nf += 1
                for f in range(nf):
                    fx[f] = pos[e, far[f], 0]
                    fy[f] = pos[e, far[f], 1]
            pix, piy = pos[e, i, 0], pos[e, i, 1]
            for s in range(first, k_n):
                t = task_id[e, i, s]
                if t < 0:
                    break
                if not relayed[e, i, s]:
                    continue
                out[e, i, s, 0] = 0.0
                out[e, i, s, 1] = 0.0
                out[e, i, s, 2] = 0.0
                best = np.inf
                j = head[t]
                while j >= 0:
                    if word:
                        near = ((bits >> np.uint64(j)) & one) != 0
                    else:
                        near = _in_reach(e, i, j, reach_r2, start, nbr, nbr_d2, seen)
                    if near and target_dist[e, j] < best:
                        best = target_dist[e, j]
                    j = nxt[j]
                _write_claim(out, e, i, s, best, slot_dist, obs_radius)
                px, py = task_pos[e, t, 0], task_pos[e, t, 1]
                kx = pix - px
                ky = piy - py
                if _nearer_free(px, py, kx * kx + ky * ky, i, far, fx, fy, nf):
                    out[e, i, s, 2] = 1.0
        if chained:
            _clear_claimants(target, e, head)

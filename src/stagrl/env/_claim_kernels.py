"""Compiled (numba) neighbour-intent kernels: the claims of each observed slot over the
agents an agent hears (:func:`claims`) and over the agents within the relay's reach for its
relayed slots (:func:`relayed_claims`), read from the comm graph (``_comm_graph``) or a
grid of the free agents (``_grid``); ``observation.claims`` / ``relayed_claims`` call them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from stagrl.env._comm_graph import _free_rows, _in_reach, _link_words, _reach_word, _search
from stagrl.env._grid import SMALL_SET, _bin, _geometry, _span
from stagrl.env._kernels import _chain_claimants, _clear_claimants, _nearer_free, _write_claim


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
            nf = _free_agents(pos, target, e, n_n, fidx, fxs, fys)
            lo_x, lo_y, cell, g = _geometry(fxs, fys, nf, radius, 4 * nf + 16)
            small = g <= 3 or nf <= SMALL_SET
            if not small:
                _bin(fxs, fys, nf, lo_x, lo_y, cell, g, cells, items, key)
        for i in range(n_n):
            c = _clear_row(task_id, e, i, k_n, out)
            if c == 0:
                continue
            if graph:
                nh = _heard_free_graph(
                    pos, target, e, i, comm_r2, start, nbr, nbr_d2, heard, hx, hy
                )
            elif small:
                nh = _heard_free_all(pos, e, i, comm_r2, nf, fidx, fxs, fys, heard, hx, hy)
            else:
                nh = _heard_free_grid(
                    pos, e, i, comm_r2, fidx, fxs, fys, lo_x, lo_y, cell, g, cells, items,
                    heard, hx, hy,
                )  # fmt: skip
            _claim_slots(
                pos, target_dist, task_id, task_pos, slot_dist, comm_r2, obs_radius, e, i, c,
                head, nxt, heard, hx, hy, nh, out,
            )  # fmt: skip
        _clear_claimants(target, e, head)


@njit(cache=True)
def _free_agents(pos, target, e, n_n, fidx, fxs, fys):  # pragma: no cover - compiled
    """Env e's free agents (no target) in ``fidx`` with their positions in ``fxs``,
    ``fys``, branch-free; returns how many."""
    nf = 0
    for j in range(n_n):
        fidx[nf] = j
        fxs[nf] = pos[e, j, 0]
        fys[nf] = pos[e, j, 1]
        nf += target[e, j] < 0
    return nf


@njit(cache=True)
def _clear_row(task_id, e, i, k_n, out):  # pragma: no cover - compiled
    """Zeroes agent i's whole row of ``out``; returns its slot count (left-aligned)."""
    c = 0
    for s in range(k_n):
        c += task_id[e, i, s] >= 0
        out[e, i, s, 0] = 0.0
        out[e, i, s, 1] = 0.0
        out[e, i, s, 2] = 0.0
    return c


@njit(cache=True)
def _heard_free_graph(
    pos, target, e, i, comm_r2, start, nbr, nbr_d2, heard, hx, hy
):  # pragma: no cover - compiled
    """The free agents i hears from its comm-graph row (edges ``nbr_d2 <= comm_r2``) in
    ``heard`` with their positions in ``hx``, ``hy``; returns how many."""
    nh = 0
    for q in range(start[e, i], start[e, i + 1]):
        j = nbr[q]
        if target[e, j] < 0 and nbr_d2[q] <= comm_r2:
            heard[nh] = j
            hx[nh] = pos[e, j, 0]
            hy[nh] = pos[e, j, 1]
            nh += 1
    return nh


@njit(cache=True)
def _heard_free_all(
    pos, e, i, comm_r2, nf, fidx, fxs, fys, heard, hx, hy
):  # pragma: no cover - compiled
    """:func:`_heard_free_graph` over every free agent, branch-free (few of them)."""
    pix, piy = pos[e, i, 0], pos[e, i, 1]
    nh = 0
    for f in range(nf):
        dx = pix - fxs[f]
        dy = piy - fys[f]
        heard[nh] = fidx[f]
        hx[nh] = fxs[f]
        hy[nh] = fys[f]
        nh += (dx * dx + dy * dy <= comm_r2) & (fidx[f] != i)
    return nh


@njit(cache=True)
def _heard_free_grid(
    pos, e, i, comm_r2, fidx, fxs, fys, lo_x, lo_y, cell, g, cells, items, heard, hx, hy
):  # pragma: no cover - compiled
    """:func:`_heard_free_graph` over the free agents in the 3 x 3 grid cells around i."""
    pix, piy = pos[e, i, 0], pos[e, i, 1]
    nh = 0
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
    return nh


@njit(cache=True)
def _claim_slots(
    pos, target_dist, task_id, task_pos, slot_dist, comm_r2, obs_radius, e, i, c, head, nxt,
    heard, hx, hy, nh, out,
):  # pragma: no cover - compiled  # fmt: skip
    """Agent i's claims of its ``c`` slots: the nearest heard claimant's lead, and whether
    one of the ``nh`` heard free agents is nearer the task."""
    pix, piy = pos[e, i, 0], pos[e, i, 1]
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
    bits = np.uint64(0)
    n_free = 0
    for e in range(e_n):
        chained = linked = False
        for j in range(n_n):
            seen[j] = -1
            mark[j] = -1
        for i in range(n_n):
            first = _first_relayed(task_id, relayed, e, i, k_n)
            if first < 0:
                continue
            if not chained:  # claimants of each task, once per env with a relayed slot
                _chain_claimants(target, e, head, nxt)
                chained = True
            if word:  # one 64-bit row per agent: each hop ORs the rows reached
                if not linked:  # the rows and the env's free agents, once per env
                    _link_words(e, n_n, reach_r2, start, nbr, nbr_d2, link)
                    n_free = 0
                    for j in range(n_n):
                        free[n_free] = j
                        n_free += target[e, j] < 0
                    linked = True
                bits = _reach_word(i, n_n, hops, link)
                nf = _far_free_word(pos, e, bits, free, n_free, far, fx, fy)
            else:  # the ball B within hops - 1 of i; the reach is B and B's neighbours
                if not linked:  # each agent's free neighbours, once per env
                    _free_rows(e, n_n, target, reach_r2, start, nbr, nbr_d2, fstart, fnbr)
                    linked = True
                nf = _far_free_ball(
                    pos, target, e, i, hops, reach_r2, start, nbr, nbr_d2, seen, queue, mark,
                    fstart, fnbr, far, fx, fy,
                )  # fmt: skip
            _rewrite_relayed(
                pos, target_dist, task_id, task_pos, slot_dist, relayed, e, i, first, k_n, word,
                bits, reach_r2, start, nbr, nbr_d2, seen, head, nxt, far, fx, fy, nf,
                obs_radius, out,
            )  # fmt: skip
        if chained:
            _clear_claimants(target, e, head)


@njit(cache=True)
def _first_relayed(task_id, relayed, e, i, k_n):  # pragma: no cover - compiled
    """Agent i's first relayed slot (-1 when it has none)."""
    for s in range(k_n):
        if task_id[e, i, s] < 0:
            break
        if relayed[e, i, s]:
            return s
    return -1


@njit(cache=True)
def _far_free_word(pos, e, bits, free, n_free, far, fx, fy):  # pragma: no cover - compiled
    """The free agents within reach (bit row ``bits``) in ``far`` with their positions in
    ``fx``, ``fy``, branch-free; returns how many."""
    one = np.uint64(1)
    nf = 0
    for f in range(n_free):
        j = free[f]
        far[nf] = j
        fx[nf] = pos[e, j, 0]
        fy[nf] = pos[e, j, 1]
        nf += ((bits >> np.uint64(j)) & one) != 0
    return nf


@njit(cache=True)
def _far_free_ball(
    pos, target, e, i, hops, reach_r2, start, nbr, nbr_d2, seen, queue, mark, fstart, fnbr, far,
    fx, fy,
):  # pragma: no cover - compiled  # fmt: skip
    """The free agents within reach of i (the ball within ``hops - 1`` hops, marked
    ``seen == i``, and its free neighbours, each once by ``mark``) in ``far`` with their
    positions in ``fx``, ``fy``; returns how many."""
    nf = 0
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
    return nf


@njit(cache=True)
def _rewrite_relayed(
    pos, target_dist, task_id, task_pos, slot_dist, relayed, e, i, first, k_n, word, bits,
    reach_r2, start, nbr, nbr_d2, seen, head, nxt, far, fx, fy, nf, obs_radius, out,
):  # pragma: no cover - compiled  # fmt: skip
    """Agent i's relayed slots from ``first`` on, rewritten over the claimants within reach
    (bit row ``bits``, or the ball ``seen == i`` and its neighbours) and the ``nf`` free
    agents within reach in ``far``."""
    one = np.uint64(1)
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

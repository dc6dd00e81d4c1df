"""Compiled (numba) kernels of a step: the slot tensors of the local star graphs (eq. 2,
11, 12; the lists themselves come from the grid kernels of ``env/_neighbours.py``), the
global list, dynamics (eq. 4-5), the task lifecycle, the expiry penalty (eq. 10), service
intent and the comm-graph reach that the torch reference reads. The torch versions in
``observation``, ``dynamics`` and ``tasks`` are the references; tests check that both
agree.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def fill_slots(
    pos, order, dist, counts, own, k, ucol, gfeat, gpos, gid, radius, tasks, edges, mask,
    task_id, relayed,
):  # pragma: no cover - compiled  # fmt: skip
    """Write the first ``k`` slots of each agent's list into the outputs, every entry (so
    they may come uninitialised): eq. 11 task features from ``gfeat``, eq. 12 edge
    features, the mask, the task ids and the relayed flag (slots past the ``own`` observed
    ones); padding slots get zeros, False and task id -1."""
    e_n, n_n = pos.shape[0], pos.shape[1]
    for e in range(e_n):
        for i in range(n_n):
            c = min(counts[e, i], k)
            for s in range(c):
                col = ucol[e, order[e, i, s]]
                for f in range(5):
                    tasks[e, i, s, f] = gfeat[e, col, f]
                dx = pos[e, i, 0] - gpos[e, col, 0]
                dy = pos[e, i, 1] - gpos[e, col, 1]
                d = np.sqrt(dist[e, i, s])
                edges[e, i, s, 0] = dx / (d + 1e-6)
                edges[e, i, s, 1] = dy / (d + 1e-6)
                edges[e, i, s, 2] = d / radius
                mask[e, i, s] = True
                task_id[e, i, s] = gid[e, col]
                relayed[e, i, s] = s >= own[e, i]
            for s in range(c, k):  # padding
                for f in range(5):
                    tasks[e, i, s, f] = 0.0
                for f in range(3):
                    edges[e, i, s, f] = 0.0
                mask[e, i, s] = False
                task_id[e, i, s] = -1
                relayed[e, i, s] = False


@njit(cache=True)
def compact_rows(mask, idx):  # pragma: no cover - compiled
    """Column indices of the True entries of each row of ``mask``, left-aligned into
    ``idx`` (pre-filled with 0); returns the row counts."""
    e_n, m_n = mask.shape
    counts = np.zeros(e_n, dtype=np.int64)
    for e in range(e_n):
        c = 0
        for j in range(m_n):
            if mask[e, j]:
                idx[e, c] = j
                c += 1
        counts[e] = c
    return counts


@njit(cache=True)
def integrate(pos, vel, goal, v_max, a_max, dt, radius, world, new_pos, new_vel, arrived):
    """eq. 4-5 with the arrive controller, per agent (rows of ``[R, 2]`` float32 arrays);
    the same arithmetic as ``dynamics.integrate_torch``, in float32."""  # pragma: no cover
    f = np.float32
    v_max, a_max, dt = f(v_max), f(a_max), f(dt)
    r2, world = f(radius) * f(radius), f(world)
    for k in range(pos.shape[0]):
        px, py, vx, vy = pos[k, 0], pos[k, 1], vel[k, 0], vel[k, 1]
        ddx, ddy = goal[k, 0] - px, goal[k, 1] - py
        sx, sy = vx * dt, vy * dt  # eq. 4 displacement
        seg2 = sx * sx + sy * sy
        s = (ddx * sx + ddy * sy) / max(seg2, f(1e-12))
        s = min(max(s, f(0.0)), f(1.0))
        mx, my = ddx - s * sx, ddy - s * sy
        hit = mx * mx + my * my <= r2
        dist = np.sqrt(ddx * ddx + ddy * ddy)
        speed = min(np.sqrt(f(2.0) * a_max * dist), v_max)
        scale = speed / max(dist, f(1e-9))
        ux, uy = (ddx * scale - vx) / dt, (ddy * scale - vy) / dt
        un = np.sqrt(ux * ux + uy * uy)
        c = min(a_max / max(un, f(1e-12)), f(1.0))
        nvx, nvy = vx + ux * c * dt, vy + uy * c * dt  # eq. 5
        vn = np.sqrt(nvx * nvx + nvy * nvy)
        c = min(v_max / max(vn, f(1e-12)), f(1.0))
        arrived[k] = hit
        if hit:
            new_pos[k, 0], new_pos[k, 1] = goal[k, 0], goal[k, 1]
            new_vel[k, 0], new_vel[k, 1] = f(0.0), f(0.0)
        else:
            new_pos[k, 0] = min(max(px + sx, f(0.0)), world)
            new_pos[k, 1] = min(max(py + sy, f(0.0)), world)
            new_vel[k, 0], new_vel[k, 1] = nvx * c, nvy * c


@njit(cache=True, inline="always")  # called per slot: no call overhead
def _write_claim(out, e, i, s, best, slot_dist, obs_radius):  # pragma: no cover - compiled
    """``out[e, i, s, :2]`` = [claimed, lead] from the nearest claimant's distance to its
    target ``best`` (inf: unclaimed, the entries stay as they are)."""
    if best < np.inf:
        out[e, i, s, 0] = 1.0
        lead = (slot_dist[e, i, s] - best) / obs_radius
        out[e, i, s, 1] = min(max(lead, -1.0), 1.0)


@njit(cache=True, inline="always")
def _nearer_free(px, py, mine, i, ids, hx, hy, n):  # pragma: no cover - compiled
    """Whether one of the free agents ``ids[:n]`` (positions ``hx``, ``hy``) is nearer to
    the task at (px, py) than agent i, whose squared distance is ``mine`` (ties: the
    lower index is nearer). An OR over the agents, without branches."""
    near = False
    for h in range(n):
        jx = hx[h] - px
        jy = hy[h] - py
        theirs = jx * jx + jy * jy
        near |= (theirs < mine) | ((theirs == mine) & (ids[h] < i))
    return near


@njit(cache=True)
def _chain_claimants(target, e, head, nxt):  # pragma: no cover - compiled
    """Chains the agents of env e by target task: ``head[t]`` is the last agent heading to
    t, ``nxt[j]`` the one before j (-1 ends a chain). ``head`` must be all -1 on entry."""
    for j in range(target.shape[1]):
        t = target[e, j]
        if t >= 0:
            nxt[j] = head[t]
            head[t] = j


@njit(cache=True)
def _clear_claimants(target, e, head):  # pragma: no cover - compiled
    """Resets ``head`` to all -1 after :func:`_chain_claimants` for env e."""
    for j in range(target.shape[1]):
        t = target[e, j]
        if t >= 0:
            head[t] = -1


@njit(cache=True)
def service_intent(
    pos,
    in_service,
    left,
    task_id,
    slot_dist,
    slot_rem,
    comm_radius,
    v_max,
    ramp,
    time_scale,
    head,
    nxt,
    next_id,
    next_eta,
    out,
):  # pragma: no cover - compiled
    """What heard agents in service do next (``observation.service_intent``):
    ``out[e, i, s] = [sooner, eta_lead]``. Each busy agent's next task is found once
    (its first feasible slot) and chained by task in ``head``/``nxt``, so each slot costs
    one walk over the busy agents heading there. Float64 ETAs, as the torch reference."""
    e_n, n_n, k_n = task_id.shape[0], task_id.shape[1], task_id.shape[2]
    rc2 = comm_radius * comm_radius
    for e in range(e_n):
        for j in range(n_n):
            next_id[j] = -1
            next_eta[j] = np.inf
            if not in_service[e, j]:
                continue
            for s in range(k_n):
                t = task_id[e, j, s]
                if t < 0:
                    break
                eta = np.float64(left[e, j]) + (np.float64(slot_dist[e, j, s]) / v_max + ramp)
                if eta <= np.float64(slot_rem[e, j, s]):
                    next_id[j] = t
                    next_eta[j] = eta
                    nxt[j] = head[t]
                    head[t] = j
                    break
        for i in range(n_n):
            for s in range(k_n):
                out[e, i, s, 0] = 0.0
                out[e, i, s, 1] = 0.0
                t = task_id[e, i, s]
                if t < 0:
                    continue
                mine = np.float64(left[e, i]) + (np.float64(slot_dist[e, i, s]) / v_max + ramp)
                best = np.inf
                sooner = False
                j = head[t]
                while j >= 0:
                    if j != i:
                        dx = pos[e, i, 0] - pos[e, j, 0]
                        dy = pos[e, i, 1] - pos[e, j, 1]
                        if dx * dx + dy * dy <= rc2:
                            theirs = next_eta[j]
                            if theirs < best:
                                best = theirs
                            if theirs < mine or (theirs == mine and j < i):
                                sooner = True
                    j = nxt[j]
                if best < np.inf:
                    out[e, i, s, 0] = 1.0 if sooner else 0.0
                    lead = (mine - best) / time_scale
                    out[e, i, s, 1] = min(max(lead, -1.0), 1.0)
        for j in range(n_n):
            if next_id[j] >= 0:
                head[next_id[j]] = -1


@njit(cache=True)
def open_counts(status, arrival, t, busy_code):  # pragma: no cover - compiled
    """Per env: arrived open tasks (``status <= busy_code``, ``arrival <= t``) and those of
    them nobody serves; ``t`` float32, as torch compares a float32 tensor with a scalar."""
    e_n, m_n = status.shape
    n_open = np.zeros(e_n, dtype=np.int64)
    n_free = np.zeros(e_n, dtype=np.int64)
    for e in range(e_n):
        n_o = n_f = 0
        for m in range(m_n):  # branch-free counts
            st = status[e, m]
            is_open = (st <= busy_code) & (arrival[e, m] <= t)
            n_o += is_open
            n_f += is_open & (st != busy_code)
        n_open[e] = n_o
        n_free[e] = n_f
    return n_open, n_free


@njit(cache=True)
def global_list(
    status, arrival, deadline, service, task_pos, target, t, world, scale, busy_code,
    gidx, gvalid, gfeat, gpos, gid, ucol, upos, gtarget, where, cols,
):  # pragma: no cover - compiled  # fmt: skip
    """The global list of arrived open tasks in index order (``SwarmEnv._observe``'s torch
    code): column ids ``gidx``/``gid``, eq. 11 features + [in_service] ``gfeat``,
    positions ``gpos``, the unserved columns ``ucol`` with positions ``upos``, and each
    agent's target column ``gtarget``. Outputs are zero-filled (``gid``, ``gtarget`` -1)
    and written only where valid; float32 arithmetic as torch's (``t``, ``world`` and
    ``scale`` are float32). ``where [M]`` is a work buffer filled with -1, ``cols [M + 1]``
    another."""
    e_n, m_n = status.shape
    one = np.float32(1.0)
    for e in range(e_n):
        n_cols = 0
        for m in range(m_n):  # the open columns, listed branch-free into `cols`
            cols[n_cols] = m
            n_cols += (status[e, m] <= busy_code) & (arrival[e, m] <= t)
        a = 0
        u = 0
        for c in range(n_cols):
            m = cols[c]
            st = status[e, m]
            px, py = task_pos[e, m, 0], task_pos[e, m, 1]
            gidx[e, a] = m
            gvalid[e, a] = True
            gid[e, a] = m
            gpos[e, a, 0] = px
            gpos[e, a, 1] = py
            srv = service[e, m]
            rem = deadline[e, m] - t
            gfeat[e, a, 0] = px / world
            gfeat[e, a, 1] = py / world
            gfeat[e, a, 2] = srv / scale
            gfeat[e, a, 3] = rem / scale
            gfeat[e, a, 4] = rem / srv
            if st == busy_code:
                gfeat[e, a, 5] = one
            else:
                ucol[e, u] = a
                upos[e, u, 0] = px
                upos[e, u, 1] = py
                u += 1
            where[m] = a
            a += 1
        for j in range(target.shape[1]):
            k = target[e, j]
            if k >= 0:
                gtarget[e, j] = where[k]
        for c in range(a):
            where[gidx[e, c]] = -1


@njit(cache=True)
def advance_tasks(
    target,
    in_service,
    arrived,
    status,
    start_time,
    end_time,
    server,
    arrival,
    deadline,
    service,
    t,
    t_new,
    first,
    tally,
    travelling,
    shared,
    starts,
    done,
    t_start,
    t_arrival,
    t_deadline,
    t_service,
    expired,
    counts,
):  # pragma: no cover - compiled
    """Stages 2 and 4-7 of a step for every env (``tasks.advance_tasks``): conflicts,
    service starts (lowest index wins), completions, expiry and freed targets, updating
    ``status``, ``start_time``, ``end_time``, ``server``, ``in_service`` and ``target`` in
    place. The writes follow the torch reference's scatter order (agents in index order,
    losers into the sink column), so the task table is the same to the bit. ``t`` and
    ``t_new`` are float32, as torch compares; ``first`` (all ``N``) and ``tally`` (all 0)
    are ``[M]`` int64 scratch, left as they came; ``counts[e]`` = [targeting, shared,
    completed, expired]."""
    e_n = target.shape[0]
    sink = status.shape[1] - 1
    for e in range(e_n):
        n_trav, n_shared = _travelling(e, target, in_service, tally, travelling, shared)
        _start_services(
            e, target, arrived, status, start_time, server, arrival, deadline, service,
            t_new, first, travelling, starts, in_service, t_arrival, t_deadline, t_service,
            sink,
        )  # fmt: skip
        n_done = _complete(
            e, target, in_service, status, start_time, end_time, t_new, starts, done,
            t_start, t_service, sink,
        )  # fmt: skip
        n_exp = _expire(e, status, end_time, arrival, deadline, t, t_new, expired, sink)
        _free_targets(e, target, in_service, status)
        counts[e, 0] = n_trav
        counts[e, 1] = n_shared
        counts[e, 2] = n_done
        counts[e, 3] = n_exp


@njit(cache=True)
def _travelling(e, target, in_service, tally, travelling, shared):  # pragma: no cover - compiled
    """Stage 2 of :func:`advance_tasks` in env ``e``: travelling agents, shared targets (ACR)."""
    n_n = target.shape[1]
    n_trav = 0
    for j in range(n_n):
        trav = target[e, j] >= 0 and not in_service[e, j]
        travelling[e, j] = trav
        if trav:
            tally[target[e, j]] += 1
            n_trav += 1
    n_shared = 0
    for j in range(n_n):
        shared[e, j] = travelling[e, j] and tally[target[e, j]] >= 2
        n_shared += shared[e, j]
    for j in range(n_n):
        if travelling[e, j]:
            tally[target[e, j]] = 0
    return n_trav, n_shared


@njit(cache=True)
def _start_services(
    e, target, arrived, status, start_time, server, arrival, deadline, service, t_new, first,
    travelling, starts, in_service, t_arrival, t_deadline, t_service, sink,
):  # fmt: skip  # pragma: no cover - compiled
    """Stage 4 of :func:`advance_tasks` in env ``e``: the lowest-index candidate starts."""
    n_n = target.shape[1]
    for j in range(n_n):
        tj = target[e, j] if target[e, j] >= 0 else sink
        t_deadline[e, j] = deadline[e, tj]
        t_arrival[e, j] = arrival[e, tj]
        t_service[e, j] = service[e, tj]
        cand = (
            travelling[e, j] and arrived[e, j] and status[e, tj] == 0 and deadline[e, tj] >= t_new
        )
        starts[e, j] = cand
        if cand and j < first[tj]:
            first[tj] = j
    for j in range(n_n):
        tj = target[e, j] if target[e, j] >= 0 else sink
        if starts[e, j]:
            starts[e, j] = first[tj] == j
    for j in range(n_n):
        if target[e, j] >= 0:
            first[target[e, j]] = n_n
    for j in range(n_n):
        slot = target[e, j] if starts[e, j] else sink
        status[e, slot] = 1
        start_time[e, slot] = t_new
        server[e, slot] = j
        in_service[e, j] = in_service[e, j] or starts[e, j]


@njit(cache=True)
def _complete(
    e, target, in_service, status, start_time, end_time, t_new, starts, done, t_start,
    t_service, sink,
):  # fmt: skip  # pragma: no cover - compiled
    """Stage 5 of :func:`advance_tasks` in env ``e``: completion (eq. 8), on site for tau_req."""
    n_n = target.shape[1]
    tol = np.float32(1e-4)
    n_done = 0
    for j in range(n_n):
        tj = target[e, j] if target[e, j] >= 0 else sink
        t_start[e, j] = start_time[e, tj]
        fin = (
            in_service[e, j] and not starts[e, j] and t_new - t_start[e, j] >= t_service[e, j] - tol
        )
        done[e, j] = fin
        n_done += fin
    for j in range(n_n):
        slot = target[e, j] if done[e, j] else sink
        status[e, slot] = 2
        end_time[e, slot] = t_new
        in_service[e, j] = in_service[e, j] and not done[e, j]
    return n_done


@njit(cache=True)
def _expire(e, status, end_time, arrival, deadline, t, t_new, expired, sink):  # pragma: no cover
    """Stage 6 of :func:`advance_tasks` in env ``e``: expiry (eq. 6) past the deadline."""
    n_exp = 0
    for c in range(sink + 1):
        gone = (status[e, c] == 0) & (deadline[e, c] < t_new) & (arrival[e, c] <= t)
        expired[e, c] = gone
        if gone:
            status[e, c] = 3
            end_time[e, c] = t_new
            n_exp += 1
    return n_exp


@njit(cache=True)
def _free_targets(e, target, in_service, status):  # pragma: no cover - compiled
    """Stage 7 of :func:`advance_tasks` in env ``e``: targets that disappeared free agents."""
    for j in range(target.shape[1]):
        tj = target[e, j]
        if not in_service[e, j] and (tj < 0 or status[e, tj] != 0):
            target[e, j] = -1


@njit(cache=True)
def expiry_penalty(pos, task_pos, expired, r2, out):  # pragma: no cover - compiled
    """eq. 10 (``reward.r_exp_tasks``): ``out[e, j]`` = minus the number of tasks with
    ``expired[e, c]`` within ``sqrt(r2)`` of agent j (float32 squared distances)."""
    for e in range(pos.shape[0]):
        for j in range(pos.shape[1]):
            out[e, j] = 0
        for c in range(expired.shape[1]):
            if not expired[e, c]:
                continue
            px, py = task_pos[e, c, 0], task_pos[e, c, 1]
            for j in range(pos.shape[1]):
                dx = pos[e, j, 0] - px
                dy = pos[e, j, 1] - py
                if dx * dx + dy * dy <= r2:
                    out[e, j] -= 1


@njit(cache=True)
def reach(pos, r2, hops, link, cur, nxt, out):  # pragma: no cover - compiled
    """``out[e, i, j]`` = j != i is within ``hops`` hops of i in the comm graph (edges:
    float32 squared distance <= ``r2``; ``observation._reach`` is the reference). Rows
    are bit sets (``link [N, W]``, ``cur``, ``nxt [W]`` uint64 words, W = ceil(N / 64)):
    each hop ORs the link rows of the agents reached so far."""
    e_n, n_n, w_n = pos.shape[0], pos.shape[1], link.shape[1]
    one = np.uint64(1)
    for e in range(e_n):
        for i in range(n_n):
            for w in range(w_n):
                link[i, w] = 0
            for j in range(n_n):
                dx = pos[e, i, 0] - pos[e, j, 0]
                dy = pos[e, i, 1] - pos[e, j, 1]
                if dx * dx + dy * dy <= r2:
                    link[i, j >> 6] |= one << np.uint64(j & 63)
        for i in range(n_n):
            for w in range(w_n):
                cur[w] = link[i, w]
            for _ in range(hops - 1):
                for w in range(w_n):
                    nxt[w] = cur[w]
                for j in range(n_n):
                    if (cur[j >> 6] >> np.uint64(j & 63)) & one:
                        for w in range(w_n):
                            nxt[w] |= link[j, w]
                for w in range(w_n):
                    cur[w] = nxt[w]
            for j in range(n_n):
                out[e, i, j] = j != i and ((cur[j >> 6] >> np.uint64(j & 63)) & one) != 0

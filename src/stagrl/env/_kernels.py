"""Compiled (numba) kernels for the per-step local star graphs (eq. 2, 11, 12).

One pass over every (env, agent) pair finds the unserved tasks within R_obs, orders them
nearest first (ties by column) and writes the padded slot tensors; it replaces about
twenty batched torch ops and a ``topk`` (docs/performance.md). The torch version in
``observation.local_graphs_torch`` is the reference; tests check that both agree.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def near_lists(pos, upos, ucount, radius, order, dist, work):  # pragma: no cover - compiled
    """Per (e, i): columns of the tasks within ``radius`` in ``order[e, i, :c]`` (nearest
    first) and their distances in ``dist``; returns counts ``[E, N]``. ``work [3, U]``
    float32: the env's task coordinates and one agent's squared distances, so the distance
    pass is a branch-free loop over contiguous arrays."""
    e_n, n_n = pos.shape[0], pos.shape[1]
    counts = np.zeros((e_n, n_n), dtype=np.int64)
    r2 = radius * radius
    ux, uy, d2s = work[0], work[1], work[2]
    for e in range(e_n):
        uc = ucount[e]
        for u in range(uc):
            ux[u] = upos[e, u, 0]
            uy[u] = upos[e, u, 1]
        for i in range(n_n):
            px, py = pos[e, i, 0], pos[e, i, 1]
            for u in range(uc):
                dx = px - ux[u]
                dy = py - uy[u]
                d2s[u] = dx * dx + dy * dy
            c = 0
            for u in range(uc):  # the columns within radius, in column order (branch-free)
                order[e, i, c] = u
                c += d2s[u] <= r2
            for m in range(c):  # insertion keeps (distance, column) ascending
                u = order[e, i, m]
                d2 = d2s[u]
                j = m
                while j > 0 and dist[e, i, j - 1] > d2:
                    dist[e, i, j] = dist[e, i, j - 1]
                    order[e, i, j] = order[e, i, j - 1]
                    j -= 1
                dist[e, i, j] = d2
                order[e, i, j] = u
            counts[e, i] = c
    return counts


@njit(cache=True)
def relay_lists(
    pos, upos, ucount, counts, comm_radius, hops, order, dist, level, queue, stamp, cand_u, cand_d
):  # pragma: no cover - compiled
    """Relayed information (ours): append to each agent's own list ``order[e, i, :c]`` the
    tasks that the agents within ``hops`` hops of the comm graph (edges: ``|p_i - p_j| <=
    comm_radius``) observe and i does not, nearest first (ties by column), with their
    squared distances from i in ``dist``; returns the new counts ``[E, N]``. Reads the
    own lists of ``near_lists`` (``counts``), which stay the prefix of each list. Work
    buffers: ``level [N]``, ``queue [N + 1]``, ``stamp [U]``, ``cand_u``, ``cand_d [U + 1]``."""
    e_n, n_n = pos.shape[0], pos.shape[1]
    total = counts.copy()
    rc2 = comm_radius * comm_radius
    for e in range(e_n):
        for u in range(ucount[e]):
            stamp[u] = -1
        for i in range(n_n):
            queue[0] = i
            tail = 1
            if hops == 1:  # the neighbours in index order, as the search below lists them
                px, py = pos[e, i, 0], pos[e, i, 1]
                for b in range(n_n):  # branch-free: unpredictable branches cost most here
                    dx = px - pos[e, b, 0]
                    dy = py - pos[e, b, 1]
                    queue[tail] = b
                    tail += (dx * dx + dy * dy <= rc2) & (b != i)
            else:  # breadth-first search of the comm graph up to `hops` hops from i
                for j in range(n_n):
                    level[j] = -1
                level[i] = 0
                head = 0
                while head < tail:
                    a = queue[head]
                    head += 1
                    if level[a] >= hops:
                        continue
                    for b in range(n_n):
                        if level[b] < 0:
                            dx = pos[e, a, 0] - pos[e, b, 0]
                            dy = pos[e, a, 1] - pos[e, b, 1]
                            if dx * dx + dy * dy <= rc2:
                                level[b] = level[a] + 1
                                queue[tail] = b
                                tail += 1
            own = counts[e, i]
            for s in range(own):
                stamp[order[e, i, s]] = i
            # the tasks the others observe and i does not, each once (branch-free)
            nc = 0
            px, py = pos[e, i, 0], pos[e, i, 1]
            for q in range(1, tail):
                j = queue[q]
                for s in range(counts[e, j]):
                    u = order[e, j, s]
                    dx = px - upos[e, u, 0]
                    dy = py - upos[e, u, 1]
                    cand_u[nc] = u
                    cand_d[nc] = dx * dx + dy * dy
                    fresh = stamp[u] != i
                    stamp[u] = i
                    nc += fresh
            # insertion sort by (distance, column), written after the own tasks
            for m in range(1, nc):
                u, d2 = cand_u[m], cand_d[m]
                k = m
                while k > 0 and (cand_d[k - 1] > d2 or (cand_d[k - 1] == d2 and cand_u[k - 1] > u)):
                    cand_u[k] = cand_u[k - 1]
                    cand_d[k] = cand_d[k - 1]
                    k -= 1
                cand_u[k] = u
                cand_d[k] = d2
            for m in range(nc):
                order[e, i, own + m] = cand_u[m]
                dist[e, i, own + m] = cand_d[m]
            c = own + nc
            total[e, i] = c
    return total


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
def claims(
    pos,
    target,
    target_dist,
    task_id,
    task_pos,
    slot_dist,
    comm_radius,
    obs_radius,
    head,
    nxt,
    free,
    heard,
    heard_pos,
    out,
):  # pragma: no cover - compiled
    """Neighbour intent per slot (``observation.claims``): ``out[e, i, s] = [claimed,
    lead, nearer_free]``, every entry written (padding slots get zeros), so ``out`` may
    come uninitialised. Claimants of each task are
    chained in ``head``/``nxt`` (one pass over the agents), so the claim part costs one
    lookup per slot; the free agents are listed once per env (``free``) and those agent i
    hears once per agent (``heard``, their positions in ``heard_pos [2, N]``), not once
    per slot. Slots are left-aligned, so a row ends at its first padding slot. An
    unclaimed task and an agent that hears no free agent skip their part, and the
    nearer-free test is an OR over the heard agents (:func:`_nearer_free`)."""
    e_n, n_n, k_n = task_id.shape[0], task_id.shape[1], task_id.shape[2]
    rc2 = comm_radius * comm_radius
    hx, hy = heard_pos[0], heard_pos[1]
    for e in range(e_n):
        _chain_claimants(target, e, head, nxt)
        nf = 0
        for j in range(n_n):  # branch-free: unpredictable branches cost most here
            free[nf] = j
            nf += target[e, j] < 0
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
            nh = 0  # the free agents i hears, in index order
            for f in range(nf):
                j = free[f]
                dx = pix - pos[e, j, 0]
                dy = piy - pos[e, j, 1]
                heard[nh] = j
                hx[nh] = pos[e, j, 0]
                hy[nh] = pos[e, j, 1]
                nh += (dx * dx + dy * dy <= rc2) & (j != i)
            for s in range(c):
                t = task_id[e, i, s]
                j = head[t]
                if j >= 0:  # claimed: the nearest heard claimant's distance to its target
                    best = np.inf
                    while j >= 0:
                        if j != i:
                            dx = pix - pos[e, j, 0]
                            dy = piy - pos[e, j, 1]
                            if dx * dx + dy * dy <= rc2 and target_dist[e, j] < best:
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
    pos,
    target,
    target_dist,
    task_id,
    task_pos,
    slot_dist,
    relayed,
    reach,
    obs_radius,
    head,
    nxt,
    far,
    far_pos,
    out,
):  # pragma: no cover - compiled
    """Relayed intent (``observation.relayed_claims``): rewrites ``out[e, i, s]`` (the
    :func:`claims` output) for every relayed slot, over the agents j with ``reach[e, i,
    j]`` (within relay_hops + 1 hops) instead of the heard ones (``far``, their positions
    in ``far_pos [2, N]``). Own slots are left alone, and an agent without a relayed slot
    costs one pass over its row."""
    e_n, n_n, k_n = task_id.shape[0], task_id.shape[1], task_id.shape[2]
    fx, fy = far_pos[0], far_pos[1]
    for e in range(e_n):
        chained = False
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
            nf = 0  # the free agents within reach of i, in index order (branch-free)
            for j in range(n_n):
                far[nf] = j
                fx[nf] = pos[e, j, 0]
                fy[nf] = pos[e, j, 1]
                nf += (target[e, j] < 0) & reach[e, i, j]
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
                    if reach[e, i, j] and target_dist[e, j] < best:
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
    e_n, n_n = target.shape[0], target.shape[1]
    sink = status.shape[1] - 1
    tol = np.float32(1e-4)
    for e in range(e_n):
        # -- 2. travelling agents and shared targets (ACR)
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
        # -- 4. service start: the lowest-index candidate per task
        for j in range(n_n):
            tj = target[e, j] if target[e, j] >= 0 else sink
            t_deadline[e, j] = deadline[e, tj]
            t_arrival[e, j] = arrival[e, tj]
            t_service[e, j] = service[e, tj]
            cand = (
                travelling[e, j]
                and arrived[e, j]
                and status[e, tj] == 0
                and deadline[e, tj] >= t_new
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
        # -- 5. completion (eq. 8): on site for tau_req
        n_done = 0
        for j in range(n_n):
            tj = target[e, j] if target[e, j] >= 0 else sink
            t_start[e, j] = start_time[e, tj]
            fin = (
                in_service[e, j]
                and not starts[e, j]
                and t_new - t_start[e, j] >= t_service[e, j] - tol
            )
            done[e, j] = fin
            n_done += fin
        for j in range(n_n):
            slot = target[e, j] if done[e, j] else sink
            status[e, slot] = 2
            end_time[e, slot] = t_new
            in_service[e, j] = in_service[e, j] and not done[e, j]
        # -- 6. expiry (eq. 6): arrived, unstarted tasks past their deadline
        n_exp = 0
        for c in range(sink + 1):
            gone = (status[e, c] == 0) & (deadline[e, c] < t_new) & (arrival[e, c] <= t)
            expired[e, c] = gone
            if gone:
                status[e, c] = 3
                end_time[e, c] = t_new
                n_exp += 1
        # -- 7. targets that disappeared free their agents
        for j in range(n_n):
            tj = target[e, j]
            if not in_service[e, j] and (tj < 0 or status[e, tj] != 0):
                target[e, j] = -1
        counts[e, 0] = n_trav
        counts[e, 1] = n_shared
        counts[e, 2] = n_done
        counts[e, 3] = n_exp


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

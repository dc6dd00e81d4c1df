"""Each agent's local star graph (eq. 2): the observed tasks within R_obs and (ours) the
ones relayed over the comm graph, nearest first, with their eq. 11 / 12 features."""

from __future__ import annotations

import math

import numpy as np
import torch

from stagrl.env._backend import _WORK, _kernels, _neighbours, _sq, _use_kernels, work_buffer
from stagrl.env.features import EDGE_FEATURES, FAR, TASK_FEATURES, edge_features


def local_graphs(
    pos: torch.Tensor,
    upos: torch.Tensor,
    uvalid: torch.Tensor,
    ucol: torch.Tensor,
    gfeat: torch.Tensor,
    gpos: torch.Tensor,
    gid: torch.Tensor,
    obs_radius: float,
    cap: int | None,
    backend: str = "auto",
    comm_radius: float = 0.0,
    relay_hops: int = 0,
    graph: tuple | None = None,
    heard: torch.Tensor | None = None,
) -> tuple[torch.Tensor, ...]:
    """Each agent's star graph (eq. 2): the unserved open tasks within R_obs, nearest first,
    then (``relay_hops > 0``, ours) the relayed ones, nearest first.

    Inputs: agent positions ``pos [E, N, 2]`` (m); the unserved tasks as global-list
    columns ``ucol [E, U]`` (valid where ``uvalid``) with positions ``upos [E, U, 2]``;
    the global list's eq. 11 features ``gfeat [E, A+1, 6]``, positions ``gpos [E, A+1, 2]``
    and ids ``gid [E, A+1]`` (row A is padding). Returns ``(tasks [E, N, K, 5],
    edges [E, N, K, 3], mask [E, N, K], task_id [E, N, K], relayed [E, N, K],
    counts [E, N])`` with K the largest count (at most ``cap``); padding slots are zero
    with id -1. ``backend`` is ``"numba"``, ``"torch"`` or ``"auto"`` (numba when
    installed).

    Relayed information (ours, docs/scenario.md): with ``relay_hops = h > 0`` agent i's
    graph also holds every such task that an agent j != i within h hops of the comm graph
    (edges between agents with ``|p_i - p_j|^2 <= comm_radius^2``) has within its R_obs and
    i has not; ``relayed`` flags those slots. They are farther from i than R_obs, so the
    own tasks come first and the whole list is nearest first; their eq. 12 edge features
    are from i itself, with ``d / R_obs > 1``. ``graph``: :func:`comm_graph` of ``pos``
    (numba backend; built here when None). ``heard [E, N, N]`` (ours, the lossy radio):
    who relays to whom over ``relay_hops`` hops, given (``radio.reach_over``); the torch
    form computes the lists then, in every backend.
    """
    args = (pos, upos, uvalid, ucol, gfeat, gpos, gid, obs_radius, cap, comm_radius, relay_hops)
    if heard is not None:
        return _local_graphs_torch(*args, heard)
    if _use_kernels(backend):
        return _local_graphs_numba(*args, graph)
    return _local_graphs_torch(*args)


def comm_graph(pos: torch.Tensor, comm_radius: float, backend: str = "auto") -> tuple | None:
    """The comm graph's neighbour lists that the numba kernels share (None for the torch
    backend): ``(start [E, N + 1], nbr, nbr_d2)``, agent i of env e hearing ``nbr[start[e,
    i]:start[e, i + 1]]`` (j != i) at float32 squared distances ``nbr_d2``. The edges are
    those within the larger of ``comm_radius**2`` and its float32 rounding, so each reader
    selects its own threshold's edges; built with a uniform grid, O(N k)."""
    if not _use_kernels(backend):
        return None
    e, n = pos.shape[:2]
    pos_np = pos.contiguous().numpy()
    r2 = max(_sq(comm_radius), float(np.float32(_sq(comm_radius))))
    start = np.empty((e, n + 1), dtype=np.int64)
    width = max(int(_WORK.get("comm_nbr", np.empty(0)).size), 16 * e * n, 1)
    while True:
        nbr = work_buffer("comm_nbr", (width,), np.int64)
        nbr_d2 = work_buffer("comm_nbr_d2", (width,), np.float32)
        need = _neighbours.comm_graph(pos_np, r2, start, nbr, nbr_d2)
        if need <= width:
            return start, nbr, nbr_d2
        width = need + need // 4 + 16


def _reach(pos: torch.Tensor, comm_radius: float, hops: int, backend: str = "torch"):
    """``[E, N, N]`` bool: j != i is within ``hops`` hops of i in the comm graph (a
    numba search per agent, or the torch matrix powers below)."""
    e, n = pos.shape[:2]
    if _use_kernels(backend):
        out = torch.empty(e, n, n, dtype=torch.bool)
        r2 = np.float32(comm_radius * comm_radius)  # torch compares in float32
        w = (n + 63) // 64
        work = np.empty((n, w), np.uint64), np.empty(w, np.uint64), np.empty(w, np.uint64)
        _kernels.reach(pos.contiguous().numpy(), r2, int(hops), *work, out.numpy())
        return out
    dx = pos[:, :, None, 0] - pos[:, None, :, 0]  # [E, N, N]
    dy = pos[:, :, None, 1] - pos[:, None, :, 1]
    link = (dx * dx + dy * dy <= comm_radius * comm_radius).float()  # [E, N, N]
    reach = link
    for _ in range(hops - 1):
        reach = ((reach + reach @ link) > 0).float()
    return (reach > 0) & ~torch.eye(n, dtype=torch.bool)


def _local_graphs_torch(
    pos, upos, uvalid, ucol, gfeat, gpos, gid, obs_radius, cap, comm_radius, relay_hops,
    heard=None,
):  # fmt: skip
    e, n = pos.shape[:2]
    width = gfeat.shape[1] - 1  # row A is padding
    upos = upos.masked_fill(~uvalid.unsqueeze(-1), FAR)
    dist = torch.cdist(pos, upos, compute_mode="donot_use_mm_for_euclid_dist")  # [E, N, U]
    own = dist <= obs_radius  # [E, N, U]
    if relay_hops:
        if heard is None:
            heard = _reach(pos, comm_radius, relay_hops)  # [E, N, N]
        relay = (torch.bmm(heard.float(), own.float()) > 0) & ~own  # [E, N, U]
        seen = own | relay
        dist = dist.masked_fill(~seen, math.inf)
    else:
        seen = own
    counts = seen.sum(-1)  # [E, N]
    k = int(counts.max()) if counts.numel() else 0
    if cap is not None:
        k = min(k, cap)
    near_d, near = torch.topk(dist, k, dim=-1, largest=False, sorted=True)  # [E, N, K]
    mask = seen.gather(-1, near)
    relayed = relay.gather(-1, near) & mask if relay_hops else torch.zeros_like(mask)
    col = torch.where(mask, ucol.gather(1, near.reshape(e, n * k)).reshape(e, n, k), width)
    col = col.reshape(e, n * k)  # [E, N*K] global-list column (A = padding row)
    lid = gid.gather(1, col).reshape(e, n, k)
    lfeat = gfeat[..., :5].gather(1, col.unsqueeze(-1).expand(-1, -1, 5)).reshape(e, n, k, 5)
    lpos = gpos.gather(1, col.unsqueeze(-1).expand(-1, -1, 2)).reshape(e, n, k, 2)
    near_d = torch.where(mask, near_d, math.inf)  # padding: unit vector 0, distance 0
    edges = edge_features(pos.unsqueeze(2) - lpos, near_d, obs_radius)
    return lfeat, edges, mask, lid, relayed, counts


_LIST_WIDTH = {"width": 16}  # slots per agent of the list buffers, grown on demand


def _local_graphs_numba(
    pos, upos, uvalid, ucol, gfeat, gpos, gid, obs_radius, cap, comm_radius, relay_hops, graph
):
    e, n = pos.shape[:2]
    u = max(upos.shape[1], 1)
    ucount = uvalid.sum(1).numpy()  # valid columns are left-aligned
    pos_np = pos.contiguous().numpy()
    upos_np = upos.contiguous().numpy()
    if relay_hops and graph is None:
        graph = comm_graph(pos, comm_radius, "numba")
    while True:  # lists wider than the buffers: grow them and build again
        width = _LIST_WIDTH["width"]
        order = work_buffer("order", (e, n, width), np.int32)
        dist2 = work_buffer("dist2", (e, n, width), np.float32)
        own = _neighbours.near_lists(pos_np, upos_np, ucount, float(obs_radius), order, dist2)
        counts = own
        if relay_hops and own.size and int(own.max()) <= width:
            counts = _neighbours.relay_lists(
                pos_np, upos_np, ucount, own, _sq(comm_radius), int(relay_hops), order,
                dist2, *graph, work_buffer("relay_stamp", (u,), np.int64),
                work_buffer("relay_seen", (n,), np.int64),
                work_buffer("relay_queue", (n,), np.int64),
            )  # fmt: skip
        most = int(counts.max()) if counts.size else 0
        if most <= width:
            break
        _LIST_WIDTH["width"] = most + most // 4 + 8
    k = int(counts.max()) if counts.size else 0
    if cap is not None:
        k = min(k, cap)
    # the kernel writes every entry, padding too
    tasks = torch.empty(e, n, k, TASK_FEATURES)
    edges = torch.empty(e, n, k, EDGE_FEATURES)
    mask = torch.empty(e, n, k, dtype=torch.bool)
    lid = torch.empty((e, n, k), dtype=torch.long)
    relayed = torch.empty(e, n, k, dtype=torch.bool)
    _kernels.fill_slots(
        pos_np,
        order,
        dist2,
        counts,
        own,
        k,
        ucol.numpy(),
        gfeat.contiguous().numpy(),
        gpos.contiguous().numpy(),
        gid.numpy(),
        float(obs_radius),
        tasks.numpy(),
        edges.numpy(),
        mask.numpy(),
        lid.numpy(),
        relayed.numpy(),
    )
    return tasks, edges, mask, lid, relayed, torch.from_numpy(counts)

"""Local star graphs (eq. 2, 11, 12) and the global graph for critics.

Everything is padded tensors plus boolean masks. Normalisation: positions by the world
side, velocities by v_max, heading by pi, energy by capacity, times by ``time_scale``
(the larger of deadline_max and service_max), distances in edge features by R_obs.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch

try:  # the compiled kernels are optional: torch computes the same observation
    if os.environ.get("STAGRL_NO_NUMBA"):
        raise ImportError("disabled by STAGRL_NO_NUMBA")
    from stagrl.env import _kernels, _neighbours
except ImportError:  # pragma: no cover - depends on the installation
    _kernels = _neighbours = None

FAR = 1e9  # position of padding tasks: never within any sensing radius

AGENT_FEATURES = 6  # [x, y, vx, vy, psi, e]                      (s_i^a, section 2.1)
TASK_FEATURES = 5  # [x, y, tau_req, tau_rem, tau_rem/tau_req]     (eq. 11)
EDGE_FEATURES = 3  # [unit(p_i - p_k) (2), |p_i - p_k|]             (eq. 12)
GLOBAL_TASK_FEATURES = 6  # eq. 11 features + [in_service]
CLAIM_FEATURES = 3  # [claimed by a heard neighbour, its lead, a heard free agent is nearer] (ours)
SERVICE_INTENT_FEATURES = 2  # [a heard busy agent's next task and it is sooner, ETA lead] (ours)


@dataclass(frozen=True)
class ObsKey:
    """One entry of the ``SwarmEnv`` observation.

    ``scope``: ``"agent"`` ``[E, N]``, ``"slot"`` ``[E, N, K]`` (the observed-task slots),
    ``"action"`` ``[E, N, K+1]``, ``"task"`` ``[E, A]`` (the global task columns), ``"env"``
    ``[E]``; then ``width`` trailing features (None: none). ``pad``: the value of padding
    slots / columns (and what buffers pad with). ``local``: read by decentralised actors.
    ``optional``: present only when a scenario option asks for it (no model reads it, and
    the training buffers do not store it)."""

    name: str
    scope: str
    dtype: torch.dtype
    width: int | None
    pad: bool | int | float
    local: bool
    doc: str
    optional: bool = False

    def shape(self, e: int, n: int, k: int, a: int) -> tuple[int, ...]:
        lead = {"agent": (e, n), "slot": (e, n, k), "action": (e, n, k + 1), "task": (e, a),
                "env": (e,)}[self.scope]  # fmt: skip
        return lead if self.width is None else (*lead, self.width)


# The observation, in one place: the env's docstring table, the buffers' padding and
# trimming, the models' shape checks and the checkpoint layout read it (tests hold the env
# to it).
OBS_SPEC: tuple[ObsKey, ...] = (
    ObsKey("agent", "agent", torch.float32, AGENT_FEATURES, 0.0, True,
           "s_i^a = [x, y, vx, vy, psi, e] normalised"),
    ObsKey("tasks", "slot", torch.float32, TASK_FEATURES, 0.0, True,
           "eq. 11 node features of observed tasks"),
    ObsKey("edges", "slot", torch.float32, EDGE_FEATURES, 0.0, True,
           "eq. 12 edge features [unit(p_i-p_k), d/R_obs]"),
    ObsKey("claims", "slot", torch.float32, CLAIM_FEATURES, 0.0, True,
           "neighbour intent [claimed, lead, nearer_free] (ours)"),
    ObsKey("task_mask", "slot", torch.bool, None, False, True,
           "slot holds an observed (or relayed) task"),
    ObsKey("relayed", "slot", torch.bool, None, False, True,
           "task heard from a neighbour, not seen (ours; ScenarioConfig.relay_hops)"),
    ObsKey("task_id", "slot", torch.long, None, -1, True,
           "episode-unique task id (-1 in padding)"),
    ObsKey("action_mask", "action", torch.bool, None, False, True,
           "index 0 (idle) always valid"),
    ObsKey("free", "agent", torch.bool, None, False, True,
           "agent may choose this step (no committed task)"),
    ObsKey("target", "agent", torch.long, None, -1, True, "current target task id (-1 none)"),
    ObsKey("in_service", "agent", torch.bool, None, False, True,
           "agent is serving its target"),
    ObsKey("time_left", "agent", torch.float32, None, 0.0, True,
           "time to the horizon / time scale (ours: the clock every agent keeps)"),
    ObsKey("global_tasks", "task", torch.float32, GLOBAL_TASK_FEATURES, 0.0, False,
           "all arrived open tasks: eq. 11 + [in_service]"),
    ObsKey("global_task_mask", "task", torch.bool, None, False, False, "real task column"),
    ObsKey("global_task_id", "task", torch.long, None, -1, False, "(-1 in padding)"),
    ObsKey("global_target", "agent", torch.long, None, -1, False,
           "column of global_tasks targeted (-1 none)"),
    ObsKey("service_left", "agent", torch.float32, None, 0.0, False,
           "service time left / time scale (0 unless in service; critics, ours)"),
    ObsKey("time", "env", torch.float32, None, 0.0, False, "simulation time t (s)"),
    ObsKey("service_intent", "slot", torch.float32, SERVICE_INTENT_FEATURES, 0.0, True,
           "heard busy agents' next tasks (ours; ScenarioConfig.service_intent)", optional=True),
)  # fmt: skip
OBS_KEYS = {key.name: key for key in OBS_SPEC}
_ALWAYS = tuple(key for key in OBS_SPEC if not key.optional)
LOCAL_KEYS = tuple(key.name for key in _ALWAYS if key.local)  # what actors read
SLOT_KEYS = tuple(key.name for key in _ALWAYS if key.scope in ("slot", "action"))
GLOBAL_SLOT_KEYS = tuple(key.name for key in _ALWAYS if key.scope == "task")


def obs_layout() -> dict[str, int]:
    """Feature widths of the observation (recorded in checkpoints; optional keys are not
    read by any model and are left out)."""
    return {key.name: key.width for key in _ALWAYS if key.width is not None}


def _use_kernels(backend: str) -> bool:
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
    if backend == "numba" and _kernels is None:
        raise ValueError("backend 'numba' needs the numba package")
    return backend == "numba" or (backend == "auto" and _kernels is not None)


def compact(mask: torch.Tensor, backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the True entries of ``mask [E, M]``, left-aligned in index order.

    Returns ``(idx [E, A], valid [E, A])`` with A the largest row count; padding has
    ``idx = 0`` and ``valid = False``.
    """
    e, m = mask.shape
    if _use_kernels(backend):
        idx = torch.zeros(e, m, dtype=torch.long)
        counts = torch.from_numpy(_kernels.compact_rows(mask.contiguous().numpy(), idx.numpy()))
        width = int(counts.max()) if e else 0
        idx = idx[:, :width]
    else:
        counts = mask.sum(1)  # [E]
        width = int(counts.max()) if e else 0
        pos = mask.long().cumsum(1) - 1  # [E, M]
        pos = torch.where(mask, pos, torch.full_like(pos, width))
        out = torch.zeros((e, width + 1), dtype=torch.long)
        out.scatter_(1, pos, torch.arange(m).expand(e, m))
        idx = out[:, :width]
    valid = torch.arange(width).unsqueeze(0) < counts.unsqueeze(1)
    return torch.where(valid, idx, torch.zeros_like(idx)), valid


def agent_features(
    pos: torch.Tensor,
    vel: torch.Tensor,
    heading: torch.Tensor,
    energy: torch.Tensor,
    world_size: float,
    v_max: float,
    energy_capacity: float,
) -> torch.Tensor:
    """``[E, N, 6]`` normalised agent state."""
    out = pos.new_empty(*heading.shape, AGENT_FEATURES)
    torch.div(pos, world_size, out=out[..., 0:2])
    torch.div(vel, v_max, out=out[..., 2:4])
    torch.div(heading, math.pi, out=out[..., 4])
    torch.div(energy, energy_capacity, out=out[..., 5])
    return out


def task_features(
    pos: torch.Tensor,
    service: torch.Tensor,
    remaining: torch.Tensor,
    world_size: float,
    time_scale: float,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``[..., 5]`` eq. 11 node features from task position (m), tau_req and tau_rem (s),
    written into ``out`` when given."""
    if out is None:
        out = torch.empty(*service.shape, TASK_FEATURES)
    torch.div(pos, world_size, out=out[..., 0:2])
    torch.div(service, time_scale, out=out[..., 2])
    torch.div(remaining, time_scale, out=out[..., 3])
    torch.div(remaining, service, out=out[..., 4])
    return out


def edge_features(delta: torch.Tensor, dist: torch.Tensor, obs_radius: float) -> torch.Tensor:
    """``[..., 3]`` eq. 12 edge features; ``delta = p_i - p_k``, ``dist = |delta|``.

    A slot with ``dist = inf`` (padding) gets all-zero features."""
    out = torch.empty(*dist.shape, EDGE_FEATURES)
    torch.div(delta, dist.unsqueeze(-1) + 1e-6, out=out[..., 0:2])
    torch.div(dist, obs_radius, out=out[..., 2])
    out[..., 2].nan_to_num_(posinf=0.0)
    return out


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
    (numba backend; built here when None).
    """
    args = (pos, upos, uvalid, ucol, gfeat, gpos, gid, obs_radius, cap, comm_radius, relay_hops)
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
    pos, upos, uvalid, ucol, gfeat, gpos, gid, obs_radius, cap, comm_radius, relay_hops
):
    e, n = pos.shape[:2]
    width = gfeat.shape[1] - 1  # row A is padding
    upos = upos.masked_fill(~uvalid.unsqueeze(-1), FAR)
    dist = torch.cdist(pos, upos, compute_mode="donot_use_mm_for_euclid_dist")  # [E, N, U]
    own = dist <= obs_radius  # [E, N, U]
    if relay_hops:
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


def global_list(
    status: torch.Tensor,
    arrival: torch.Tensor,
    deadline: torch.Tensor,
    service: torch.Tensor,
    task_pos: torch.Tensor,
    target: torch.Tensor,
    t: float,
    world_size: float,
    time_scale: float,
    busy_code: int,
    backend: str = "auto",
) -> dict[str, torch.Tensor]:
    """The global list: every arrived open task (``status <= busy_code``, ``arrival <= t``;
    ``busy_code`` = in service), in task-index order, and its unserved part.

    Inputs: the task table ``status``, ``arrival``, ``deadline``, ``service`` ``[E, M]``
    and ``task_pos [E, M, 2]`` (m), the agents' targets ``target [E, N]`` (task id, -1
    none; always an open task) and the time ``t`` (s). Returns a dict: ``gidx`` /
    ``gvalid [E, A]`` (task index of each column, 0 in padding), with one padding column
    A: ``gfeat [E, A+1, 6]`` (eq. 11 + [in_service], zeros in padding), ``gpos [E, A+1,
    2]`` (m), ``gid [E, A+1]`` (-1 in padding); the unserved columns ``ucol`` / ``uvalid
    [E, U]`` and their positions ``upos [E, U, 2]``; ``gtarget [E, N]`` (column of each
    agent's target, -1 none). ``backend``: one numba kernel (two passes: counts, then the
    columns) or the torch reference below it."""
    e = status.shape[0]
    if _use_kernels(backend):
        tf = np.float32(t)  # torch compares in float32
        st_np, arr_np = status.numpy(), arrival.numpy()
        n_open, n_free = _kernels.open_counts(st_np, arr_np, tf, busy_code)
        width = int(n_open.max()) if e else 0
        u = int(n_free.max()) if e else 0
        out = {
            "gidx": torch.zeros(e, width, dtype=torch.long),
            "gvalid": torch.zeros(e, width, dtype=torch.bool),
            "gfeat": torch.zeros(e, width + 1, GLOBAL_TASK_FEATURES),
            "gpos": torch.zeros(e, width + 1, 2),
            "gid": torch.full((e, width + 1), -1, dtype=torch.long),
            "ucol": torch.zeros(e, u, dtype=torch.long),
            "upos": torch.zeros(e, u, 2),
            "gtarget": torch.full(target.shape, -1, dtype=torch.long),
        }
        where = work_buffer("global_where", (status.shape[1],), np.int64)
        where.fill(-1)
        _kernels.global_list(
            st_np, arr_np, deadline.numpy(), service.numpy(), task_pos.contiguous().numpy(),
            target.contiguous().numpy(), tf, np.float32(world_size),
            np.float32(time_scale), busy_code, *(out[k].numpy() for k in (
                "gidx", "gvalid", "gfeat", "gpos", "gid", "ucol", "upos", "gtarget")),
            where, work_buffer("global_cols", (status.shape[1] + 1,), np.int64),
        )  # fmt: skip
        out["uvalid"] = torch.arange(u).unsqueeze(0) < torch.from_numpy(n_free).unsqueeze(1)
        return out
    rows = torch.arange(e).unsqueeze(1)  # [E, 1]
    open_ = (status <= busy_code) & (arrival <= t)  # [E, M]
    gidx, gvalid = compact(open_, backend)  # [E, A]
    width = gidx.shape[1]
    # one padding row at column A (zero features, id -1) that padded slots point to
    gidx_p = torch.cat([gidx, torch.zeros(e, 1, dtype=torch.long)], 1)  # [E, A+1]
    gvalid_p = torch.cat([gvalid, torch.zeros(e, 1, dtype=torch.bool)], 1)
    gpos = task_pos[rows, gidx_p] * gvalid_p.unsqueeze(-1)  # [E, A+1, 2] metres
    gbusy = (status.gather(1, gidx_p) == busy_code) & gvalid_p  # [E, A+1]
    gserv = service.gather(1, gidx_p)
    grem = deadline.gather(1, gidx_p) - t
    gfeat = torch.empty(e, width + 1, GLOBAL_TASK_FEATURES)  # [E, A+1, 6]
    task_features(gpos, gserv, grem, world_size, time_scale, out=gfeat[..., :5])
    gfeat[..., 5] = gbusy
    gfeat.mul_(gvalid_p.unsqueeze(-1))
    gid_p = torch.where(gvalid_p, gidx_p, -1)  # [E, A+1]
    ucol, uvalid = compact(gvalid & ~gbusy[:, :width], backend)  # [E, U] global-list columns
    upos = gpos.gather(1, ucol.unsqueeze(-1).expand(-1, -1, 2))  # [E, U, 2]
    # where each agent's target sits in the global list
    m = status.shape[1]
    where = torch.full((e, m), -1, dtype=torch.long)
    where.scatter_(1, torch.where(gvalid, gidx, m - 1), torch.arange(width).expand_as(gidx))
    where[:, -1] = -1
    gtarget = torch.where(target >= 0, where.gather(1, target.clamp_min(0)), -1)
    return {
        "gidx": gidx, "gvalid": gvalid, "gfeat": gfeat, "gpos": gpos, "gid": gid_p,
        "ucol": ucol, "uvalid": uvalid, "upos": upos, "gtarget": gtarget,
    }  # fmt: skip


def claims(
    pos: torch.Tensor,
    target: torch.Tensor,
    target_dist: torch.Tensor,
    task_id: torch.Tensor,
    task_pos: torch.Tensor,
    slot_dist: torch.Tensor,
    comm_radius: float,
    obs_radius: float,
    num_task_ids: int,
    backend: str = "auto",
    graph: tuple | None = None,
) -> torch.Tensor:
    """Neighbour intent per observed slot, ``[E, N, K, 3]`` (not in the paper; see
    docs/scenario.md, *Neighbour intent*).

    Agent i hears the position and current target of every other agent j within
    ``comm_radius``. For the task in slot s of agent i: ``claimed`` = 1 when some heard j
    flies to it; ``lead`` = ``(d_is - min_j d_j) / R_obs`` clipped to [-1, 1] over those
    claimants (> 0: a claimant is nearer its target than i is), 0 when unclaimed;
    ``nearer_free`` = 1 when a heard agent without a target is nearer to the task than i
    (squared distances; a tie goes to the lower index). Inputs: agent positions ``pos [E,
    N, 2]`` (m), targets ``target [E, N]`` (task id or -1), each agent's distance to its
    target ``target_dist [E, N]`` (m), the slots' task ids ``task_id [E, N, K]`` (-1 =
    padding) and distances ``slot_dist [E, N, K]`` (m), and every task's position
    ``task_pos [E, M, 2]`` (m) indexed by task id; task ids are below ``num_task_ids``.
    ``graph``: :func:`comm_graph` of ``pos`` (numba backend; when None the kernel finds the
    heard free agents in a grid of the free agents alone, cheaper without relay)."""
    e, n, k = task_id.shape
    if _use_kernels(backend):
        given = graph is not None  # else the kernel bins the free agents itself
        if not given:
            graph = (np.zeros((e, n + 1), np.int64), np.zeros(1, np.int64), np.zeros(1, np.float32))
        out = torch.empty(e, n, k, CLAIM_FEATURES)  # the kernel writes every entry
        head = work_buffer("claim_head", (num_task_ids,), np.int64)
        head.fill(-1)
        _neighbours.claims(
            *_arrays(pos, target, target_dist, task_id, task_pos, slot_dist),
            _sq(comm_radius), float(obs_radius), given, *graph, head,
            work_buffer("claim_next", (n,), np.int64),
            work_buffer("claim_heard", (n,), np.int64),
            work_buffer("claim_heard_pos", (2, n), np.float32),
            out.numpy(),
        )  # fmt: skip
        return out
    return _claims_torch(
        pos, target, target_dist, task_id, task_pos, slot_dist,
        _reach(pos, comm_radius, 1), obs_radius,
    )  # fmt: skip


def relayed_claims(
    claim: torch.Tensor,
    relayed: torch.Tensor,
    pos: torch.Tensor,
    target: torch.Tensor,
    target_dist: torch.Tensor,
    task_id: torch.Tensor,
    task_pos: torch.Tensor,
    slot_dist: torch.Tensor,
    comm_radius: float,
    obs_radius: float,
    relay_hops: int,
    num_task_ids: int,
    backend: str = "auto",
    graph: tuple | None = None,
) -> torch.Tensor:
    """``claim`` (:func:`claims`) with every relayed slot's entries computed over the agents
    within ``relay_hops + 1`` hops instead of the heard ones (ours,
    ``ScenarioConfig.relay_claims``): the agents that relay a task also pass on who they
    hear flying to it and who of them is free, so a relayed task's claimants and free
    competitors are known as far as the relay reaches. Own slots are unchanged. The numba
    backend rewrites ``claim`` in place and visits only the relayed slots, searching the
    comm graph (``graph``, :func:`comm_graph`; built here when None) from each agent that
    has one; the edges of that search are those within the float32 rounding of
    ``comm_radius**2``, as the torch form's ``[E, N, N]`` reach compares."""
    if not bool(relayed.any()):
        return claim
    if _use_kernels(backend):
        if graph is None:
            graph = comm_graph(pos, comm_radius, backend)
        n = pos.shape[1]
        head = work_buffer("claim_head", (num_task_ids,), np.int64)
        head.fill(-1)
        _neighbours.relayed_claims(
            *_arrays(pos, target, target_dist, task_id, task_pos, slot_dist, relayed),
            int(relay_hops) + 1, np.float32(_sq(comm_radius)), float(obs_radius), *graph, head,
            work_buffer("claim_next", (n,), np.int64),
            work_buffer("claim_free", (n,), np.int64),
            work_buffer("claim_heard_pos", (2, n), np.float32),
            work_buffer("relay_seen", (n,), np.int64),
            work_buffer("relay_queue", (n,), np.int64),
            claim.numpy(),
        )  # fmt: skip
        return claim
    reach = _reach(pos, comm_radius, relay_hops + 1, backend)  # [E, N, N]
    far = _claims_torch(pos, target, target_dist, task_id, task_pos, slot_dist, reach, obs_radius)
    return torch.where(relayed.unsqueeze(-1), far, claim)


def _claims_torch(pos, target, target_dist, task_id, task_pos, slot_dist, heard, obs_radius):
    """The torch form of :func:`claims` over a given ``heard [E, N, N]`` relation."""
    e, n, k = task_id.shape
    valid = (task_id >= 0).unsqueeze(-1)  # [E, N, K, 1]
    has = (target >= 0)[:, None, None, :]  # [E, 1, 1, N]
    match = (task_id.unsqueeze(-1) == target[:, None, None, :]) & heard.unsqueeze(2) & valid
    best = torch.where(match, target_dist[:, None, None, :], math.inf).amin(-1)  # [E, N, K]
    claimed = match.any(-1)
    lead = ((slot_dist - best) / obs_radius).clamp(-1.0, 1.0)
    slot_pos = task_pos[torch.arange(e)[:, None], task_id.clamp_min(0).view(e, -1)]
    slot_pos = slot_pos.view(e, n, k, 2)  # [E, N, K, 2]
    kx = pos[:, :, None, 0] - slot_pos[..., 0]  # [E, N, K]
    ky = pos[:, :, None, 1] - slot_pos[..., 1]
    mine = kx * kx + ky * ky
    jx = pos[:, None, None, :, 0] - slot_pos[..., 0].unsqueeze(-1)  # [E, N, K, N]
    jy = pos[:, None, None, :, 1] - slot_pos[..., 1].unsqueeze(-1)
    theirs = jx * jx + jy * jy
    lower = torch.arange(n).view(1, 1, 1, n) < torch.arange(n).view(1, n, 1, 1)
    closer = (theirs < mine.unsqueeze(-1)) | ((theirs == mine.unsqueeze(-1)) & lower)
    nearer = (heard.unsqueeze(2) & ~has & valid & closer).any(-1)
    out = torch.zeros(e, n, k, CLAIM_FEATURES)
    out[..., 0] = claimed.to(out.dtype)
    out[..., 1] = torch.where(claimed, lead, 0.0)
    out[..., 2] = nearer.to(out.dtype)
    return out


def service_intent(
    pos: torch.Tensor,
    in_service: torch.Tensor,
    left: torch.Tensor,
    task_id: torch.Tensor,
    slot_dist: torch.Tensor,
    slot_rem: torch.Tensor,
    comm_radius: float,
    v_max: float,
    a_max: float,
    time_scale: float,
    num_task_ids: int,
    backend: str = "auto",
) -> torch.Tensor:
    """What heard agents in service will do next, per observed slot, ``[E, N, K, 2]``
    (ours, not in the paper; docs/scenario.md, *Neighbour intent*; built only with
    ``ScenarioConfig.service_intent``).

    ETA of agent j to the task in its slot s: ``left_j + (d_js / v_max + v_max / a_max)``
    (s; ``left_j`` = time left of j's service, 0 when not in service; the travel estimate
    of ``hungarian-dl``), in float64. The *next task* of an agent in service is its first
    slot (nearest first) whose ETA is within the task's ``tau_rem``: what it will serve
    when done if nobody else does. For the task in slot s of agent i, over the agents j
    != i in service within ``comm_radius`` of i whose next task it is: ``sooner`` = 1 when
    one of them has a smaller ETA than i's own (a tie goes to the lower index);
    ``eta_lead`` = ``(ETA_is - min_j ETA_j) / time_scale`` clipped to [-1, 1] (> 0: a busy
    neighbour gets there first), 0 when there is none. Inputs: ``pos [E, N, 2]`` (m),
    ``in_service [E, N]``, ``left [E, N]`` (s, f32), the slots' ``task_id [E, N, K]``
    (-1 = padding, left-aligned), distances ``slot_dist [E, N, K]`` (m) and ``tau_rem``
    ``slot_rem [E, N, K]`` (s); task ids are below ``num_task_ids``."""
    e, n, k = task_id.shape
    ramp = v_max / a_max
    if k == 0:
        return torch.zeros(e, n, 0, SERVICE_INTENT_FEATURES)
    if _use_kernels(backend):
        out = torch.empty(e, n, k, SERVICE_INTENT_FEATURES)
        head = work_buffer("intent_head", (num_task_ids,), np.int64)
        nxt = work_buffer("intent_next", (n,), np.int64)
        nid = work_buffer("intent_id", (n,), np.int64)
        neta = work_buffer("intent_eta", (n,), np.float64)
        head.fill(-1)
        _kernels.service_intent(
            *_arrays(pos, in_service, left, task_id, slot_dist, slot_rem),
            float(comm_radius),
            float(v_max),
            float(ramp),
            float(time_scale),
            head,
            nxt,
            nid,
            neta,
            out.numpy(),
        )
        return out
    valid = task_id >= 0  # [E, N, K]
    eta = left.double().unsqueeze(-1) + (slot_dist.double() / v_max + ramp)  # [E, N, K] s
    feasible = valid & (eta <= slot_rem.double()) & in_service.unsqueeze(-1)
    first = feasible.long().argmax(-1, keepdim=True)  # [E, N, 1] first feasible slot
    has = feasible.any(-1)  # [E, N] busy agents with a next task
    next_id = torch.where(has, task_id.gather(-1, first).squeeze(-1), -1)  # [E, N]
    next_eta = torch.where(has, eta.gather(-1, first).squeeze(-1), math.inf)  # [E, N]
    dx = pos[:, :, None, 0] - pos[:, None, :, 0]  # [E, N, N]
    dy = pos[:, :, None, 1] - pos[:, None, :, 1]
    heard = (dx * dx + dy * dy <= comm_radius * comm_radius) & ~torch.eye(n, dtype=torch.bool)
    match = (task_id.unsqueeze(-1) == next_id[:, None, None, :]) & valid.unsqueeze(-1)
    match &= heard.unsqueeze(2) & has[:, None, None, :]  # [E, N, K, N]
    theirs = next_eta[:, None, None, :]  # [E, 1, 1, N]
    mine = eta.unsqueeze(-1)  # [E, N, K, 1]
    lower = torch.arange(n).view(1, 1, 1, n) < torch.arange(n).view(1, n, 1, 1)
    sooner = (match & ((theirs < mine) | ((theirs == mine) & lower))).any(-1)  # [E, N, K]
    best = torch.where(match, theirs, math.inf).amin(-1)  # [E, N, K]
    lead = ((eta - best) / time_scale).clamp(-1.0, 1.0)
    out = torch.zeros(e, n, k, SERVICE_INTENT_FEATURES)
    out[..., 0] = sooner.to(out.dtype)
    out[..., 1] = torch.where(match.any(-1), lead, 0.0).to(out.dtype)
    return out

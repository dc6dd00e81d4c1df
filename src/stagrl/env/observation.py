"""The observation of ``SwarmEnv``: its spec (``OBS_SPEC``), the global graph for critics
and, re-exported here, the local star graphs (eq. 2, 11, 12) and neighbour intent.

Everything is padded tensors plus boolean masks. Normalisation: positions by the world
side, velocities by v_max, heading by pi, energy by capacity, times by ``time_scale``
(the larger of deadline_max and service_max), distances in edge features by R_obs.

Where each part lives: ``features.py`` (feature widths, eq. 11 / 12 maps),
``star_graphs.py`` (local star graphs, the comm graph), ``neighbour_intent.py`` (claims,
service intent), ``_backend.py`` (numba or torch, the kernels' work buffers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from stagrl.env._backend import (  # noqa: F401  (re-exported: dynamics, tasks, tests)
    _WORK,
    _arrays,
    _kernels,
    _neighbours,
    _sq,
    _use_kernels,
    work_buffer,
)
from stagrl.env.features import (  # noqa: F401  (re-exported: models, buffers, tests)
    AGENT_FEATURES,
    CLAIM_FEATURES,
    EDGE_FEATURES,
    FAR,
    GLOBAL_TASK_FEATURES,
    SERVICE_INTENT_FEATURES,
    TASK_FEATURES,
    agent_features,
    edge_features,
    task_features,
)
from stagrl.env.neighbour_intent import (  # noqa: F401  (re-exported: SwarmEnv, tests)
    _claims_torch,
    claims,
    heard_claims,
    relayed_claims,
    service_intent,
)
from stagrl.env.star_graphs import (  # noqa: F401  (re-exported: SwarmEnv, tests)
    _LIST_WIDTH,
    _local_graphs_numba,
    _local_graphs_torch,
    _reach,
    comm_graph,
    local_graphs,
)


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
    ObsKey("agent_type", "agent", torch.long, None, -1, True,
           "capability type (ours; ScenarioConfig.num_task_types)", optional=True),
    ObsKey("task_type", "slot", torch.long, None, -1, True,
           "type a slot's task requires (ours; -1 in padding)", optional=True),
    ObsKey("global_task_type", "task", torch.long, None, -1, False,
           "type a column's task requires (ours; -1 in padding)", optional=True),
    ObsKey("agent_kin", "agent", torch.float32, 2, 0.0, True,
           "own speed class [v_max, a_max] / the scenario's (ours; speed_classes)",
           optional=True),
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
    args = (status, arrival, deadline, service, task_pos, target, t, world_size, time_scale)
    if _use_kernels(backend):
        return _global_list_numba(*args, busy_code)
    return _global_list_torch(*args, busy_code, backend)


def _global_list_numba(
    status, arrival, deadline, service, task_pos, target, t, world_size, time_scale, busy_code
):
    """:func:`global_list` by one numba kernel (two passes: counts, then the columns)."""
    e = status.shape[0]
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


def _global_list_torch(
    status, arrival, deadline, service, task_pos, target, t, world_size, time_scale, busy_code,
    backend,
):  # fmt: skip
    """The torch reference of :func:`global_list`."""
    e = status.shape[0]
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

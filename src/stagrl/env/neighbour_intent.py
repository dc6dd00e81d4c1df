"""Neighbour intent per observed slot (ours, docs/scenario.md, *Neighbour intent*): who of
the heard agents flies to each observed task (``claims``, also over the relay:
``relayed_claims``) and what heard agents in service will do next (``service_intent``)."""

from __future__ import annotations

import math

import numpy as np
import torch

from stagrl.env._backend import _arrays, _kernels, _neighbours, _sq, _use_kernels, work_buffer
from stagrl.env.features import CLAIM_FEATURES, SERVICE_INTENT_FEATURES
from stagrl.env.star_graphs import _reach, comm_graph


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


def _claims_torch(
    pos, target, target_dist, task_id, task_pos, slot_dist, heard, obs_radius, sender=None,
    serve=None,
):  # fmt: skip
    """The torch form of :func:`claims` over a given ``heard [E, N, N]`` relation.

    ``sender`` (ours, the lossy radio): ``(pos, target, target_dist)`` of the heard agents
    as their messages state them (sent ``radio_latency`` steps ago) instead of the current
    ones; ``serve [E, N, K, N]`` (ours, capability types): heard agent j counts for slot s
    of agent i only where it can serve that slot's task."""
    s_pos, s_target, s_dist = (pos, target, target_dist) if sender is None else sender
    e, n, k = task_id.shape
    valid = (task_id >= 0).unsqueeze(-1)  # [E, N, K, 1]
    has = (s_target >= 0)[:, None, None, :]  # [E, 1, 1, N]
    link = heard.unsqueeze(2) if serve is None else heard.unsqueeze(2) & serve  # [E, N, *, N]
    match = (task_id.unsqueeze(-1) == s_target[:, None, None, :]) & link & valid
    best = torch.where(match, s_dist[:, None, None, :], math.inf).amin(-1)  # [E, N, K]
    claimed = match.any(-1)
    lead = ((slot_dist - best) / obs_radius).clamp(-1.0, 1.0)
    slot_pos = task_pos[torch.arange(e)[:, None], task_id.clamp_min(0).view(e, -1)]
    slot_pos = slot_pos.view(e, n, k, 2)  # [E, N, K, 2]
    kx = pos[:, :, None, 0] - slot_pos[..., 0]  # [E, N, K]
    ky = pos[:, :, None, 1] - slot_pos[..., 1]
    mine = kx * kx + ky * ky
    jx = s_pos[:, None, None, :, 0] - slot_pos[..., 0].unsqueeze(-1)  # [E, N, K, N]
    jy = s_pos[:, None, None, :, 1] - slot_pos[..., 1].unsqueeze(-1)
    theirs = jx * jx + jy * jy
    lower = torch.arange(n).view(1, 1, 1, n) < torch.arange(n).view(1, n, 1, 1)
    closer = (theirs < mine.unsqueeze(-1)) | ((theirs == mine.unsqueeze(-1)) & lower)
    nearer = (link & ~has & valid & closer).any(-1)
    out = torch.zeros(e, n, k, CLAIM_FEATURES)
    out[..., 0] = claimed.to(out.dtype)
    out[..., 1] = torch.where(claimed, lead, 0.0)
    out[..., 2] = nearer.to(out.dtype)
    return out


def heard_claims(
    pos: torch.Tensor,
    target: torch.Tensor,
    target_dist: torch.Tensor,
    task_id: torch.Tensor,
    task_pos: torch.Tensor,
    slot_dist: torch.Tensor,
    heard: torch.Tensor,
    obs_radius: float,
    sender: tuple | None = None,
    types: tuple | None = None,
    backend: str = "auto",
) -> torch.Tensor:
    """:func:`claims` over a given ``heard [E, N, N]`` relation (receiver, sender), the
    form the scenario features of ours use (docs/scenario.md): ``sender`` = ``(pos,
    target, target_dist)`` as the heard agents' messages state them (default: the current
    ones); ``types`` = ``(slot_type [E, N, K], agent_type [E, N])``: a heard agent counts for
    a slot only when it is of the slot's type. A numba kernel (``_fleet_kernels``) or the
    torch form (:func:`_claims_torch`), the same bits."""
    s_pos, s_target, s_dist = (pos, target, target_dist) if sender is None else sender
    if _use_kernels(backend):
        from stagrl.env import _fleet_kernels

        e, n, k = task_id.shape
        out = torch.empty(e, n, k, CLAIM_FEATURES)  # the kernel writes every entry
        use = types is not None
        slot_type, s_type = types if use else (task_id, target)  # unread without types
        _fleet_kernels.heard_claims(
            *_arrays(pos, task_id, task_pos, slot_dist, s_pos, s_target, s_dist, heard),
            use, *_arrays(slot_type, s_type), float(obs_radius), out.numpy(),
        )  # fmt: skip
        return out
    serve = None
    if types is not None:
        serve = types[0].unsqueeze(-1) == types[1][:, None, None, :]  # [E, N, K, N]
    return _claims_torch(
        pos, target, target_dist, task_id, task_pos, slot_dist, heard, obs_radius,
        (s_pos, s_target, s_dist), serve,
    )  # fmt: skip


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

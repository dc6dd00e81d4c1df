"""Compiled (numba) kernel of the neighbour intent with the scenario features of ours
(docs/scenario.md, *Heterogeneous fleet*, *Lossy radio*): the claims over a given
receiver-sender relation and the senders' stated positions and targets, counting only the
senders of a slot's type. The torch form is ``neighbour_intent._claims_torch``; both give
the same bits (``tests/test_scenario_features.py``)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def heard_claims(
    pos, task_id, task_pos, slot_dist, s_pos, s_target, s_dist, heard, use_types, slot_type,
    s_type, obs_radius, out,
):  # pragma: no cover - compiled  # fmt: skip
    """``out [E, N, K, 3]`` = [claimed, lead, nearer_free] of every slot, every entry written:
    over the senders j with ``heard[e, i, j]`` (and, with ``use_types``, ``s_type[e, j] ==
    slot_type[e, i, s]``), a claimant is a sender whose stated target is the slot's task
    (lead from the nearest one's stated distance), a free sender is nearer when its stated
    position is (squared, float32; ties to the lower index)."""
    f = np.float32
    radius = f(obs_radius)
    e_n, n_n, k_n = task_id.shape
    for e in range(e_n):
        for i in range(n_n):
            for s in range(k_n):
                out[e, i, s, 0] = f(0.0)
                out[e, i, s, 1] = f(0.0)
                out[e, i, s, 2] = f(0.0)
                t = task_id[e, i, s]
                if t < 0:
                    continue
                tx, ty = task_pos[e, t, 0], task_pos[e, t, 1]
                kx, ky = pos[e, i, 0] - tx, pos[e, i, 1] - ty
                mine = kx * kx + ky * ky
                best = f(np.inf)
                claimed = False
                nearer = False
                for j in range(n_n):
                    if not heard[e, i, j]:
                        continue
                    if use_types and s_type[e, j] != slot_type[e, i, s]:
                        continue
                    tj = s_target[e, j]
                    if tj == t:
                        claimed = True
                        best = min(best, s_dist[e, j])
                    elif tj < 0:
                        jx, jy = s_pos[e, j, 0] - tx, s_pos[e, j, 1] - ty
                        theirs = jx * jx + jy * jy
                        nearer |= (theirs < mine) | ((theirs == mine) & (j < i))
                if claimed:
                    out[e, i, s, 0] = f(1.0)
                    lead = (slot_dist[e, i, s] - best) / radius
                    out[e, i, s, 1] = min(max(lead, f(-1.0)), f(1.0))
                if nearer:
                    out[e, i, s, 2] = f(1.0)


@njit(cache=True, inline="always")
def _mix(x):  # pragma: no cover - compiled
    """splitmix64's finaliser (``radio._mix``), in wrapping uint64 arithmetic."""
    x = x ^ (x >> np.uint64(30))
    x = x * np.uint64(0xBF58476D1CE4E5B9)
    x = x ^ (x >> np.uint64(27))
    x = x * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@njit(cache=True)
def radio_links(pos, step_hash, pair_hash, r2, loss, out):  # pragma: no cover - compiled
    """``out [E, N, N]`` = the messages of this step that arrive (receiver i, sender j):
    ``j != i`` within ``r2`` (float32 squared distance) and not lost, the draw ``u =
    mix(step_hash[e] ^ pair_hash[i, j])`` as ``radio.uniforms`` makes it."""
    e_n, n_n = pos.shape[0], pos.shape[1]
    scale = 1.0 / 2.0**53
    for e in range(e_n):
        for i in range(n_n):
            for j in range(n_n):
                dx = pos[e, i, 0] - pos[e, j, 0]
                dy = pos[e, i, 1] - pos[e, j, 1]
                near = (dx * dx + dy * dy <= r2) & (i != j)
                if near and loss > 0.0:
                    h = _mix(step_hash[e] ^ pair_hash[i, j])
                    near = float(h >> np.uint64(11)) * scale >= loss
                out[e, i, j] = near

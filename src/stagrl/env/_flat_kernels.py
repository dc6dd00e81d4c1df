"""Compiled (numba) flat views: the local observations, action masks and global state of
:mod:`stagrl.env.flat` written in one pass (:func:`fill_views`), every entry once, padding
included, so the batched TorchRL env needs no zeroed buffers and no intermediate
concatenation. ``flat.views`` calls it; ``flat.local_observation``, ``action_mask`` and
``global_state`` are the readable reference it is held equal to
(``tests/test_env_torchrl.py``).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def fill_views(
    agent, tasks, edges, claims, seen, free, gtasks, gmask, local, mask, state, dropped
):  # pragma: no cover - compiled
    """Writes every entry of ``local [E, N, 6 + 12K]``, ``mask [E, N, K + 1]`` and
    ``state [E, 6N + 7A]`` (layouts in :mod:`stagrl.env.flat`) from the observation's
    ``agent [E, N, 6]``, ``tasks [E, N, K', 5]``, ``edges``/``claims [E, N, K', 3]``,
    ``seen``/``task_mask [E, N, K']``, ``free [E, N]``, ``gtasks [E, A', 6]`` and
    ``gmask [E, A']`` (K' <= K), and in ``dropped [E]`` the open tasks beyond the A slots."""
    e_n, n_n, kk = seen.shape[0], seen.shape[1], seen.shape[2]
    k = mask.shape[2] - 1
    presence = 6 + 11 * k  # first presence bit
    a = (state.shape[1] - 6 * n_n) // 7
    keep = min(gmask.shape[1], a)
    for i in range(e_n):
        for j in range(n_n):
            row = local[i, j]
            for f in range(6):
                row[f] = agent[i, j, f]
            col = 6
            for s in range(kk):
                for f in range(5):
                    row[col + f] = tasks[i, j, s, f]
                for f in range(3):
                    row[col + 5 + f] = edges[i, j, s, f]
                for f in range(3):
                    row[col + 8 + f] = claims[i, j, s, f]
                col += 11
            row[col:presence] = 0.0
            is_free = free[i, j]
            mask[i, j, 0] = True
            for s in range(kk):
                row[presence + s] = 1.0 if seen[i, j, s] else 0.0
                mask[i, j, 1 + s] = seen[i, j, s] and is_free
            row[presence + kk :] = 0.0
            mask[i, j, 1 + kk :] = False
        srow = state[i]
        for j in range(n_n):
            for f in range(6):
                srow[6 * j + f] = agent[i, j, f]
        base = 6 * n_n
        for t in range(keep):
            for f in range(6):
                srow[base + 6 * t + f] = gtasks[i, t, f]
            srow[base + 6 * a + t] = 1.0 if gmask[i, t] else 0.0
        srow[base + 6 * keep : base + 6 * a] = 0.0
        srow[base + 6 * a + keep :] = 0.0
        cut = 0
        for t in range(keep, gmask.shape[1]):
            if gmask[i, t]:
                cut += 1
        dropped[i] = cut

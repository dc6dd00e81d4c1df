"""Generalised advantage estimation (paper eq. 26-27), as a pure tensor function."""

from __future__ import annotations

import torch
from torch import Tensor


def gae(
    rewards: Tensor, values: Tensor, dones: Tensor, gamma: float, lam: float
) -> tuple[Tensor, Tensor]:
    """Advantages and returns of a rollout ``[T, B, ...]``.

    ``rewards[t]`` is the reward of step t, ``values[t]`` = V(S_t) for t = 0..T (``values[T]``
    bootstraps the state after the last step), ``dones[t]`` is true when the episode ended
    with step t (then nothing is bootstrapped from ``values[t + 1]``). Trailing dimensions
    (agents) broadcast; ``dones`` may have fewer trailing dimensions than ``rewards``.

    eq. 27: delta_t = r_t + gamma V(S_{t+1}) (1 - d_t) - V(S_t)
    eq. 26: A_t = sum_l (gamma lam)^l delta_{t+l}, cut at episode ends
    Returns ``(advantages [T, B, ...], returns = advantages + values[:T])``.
    """
    if values.shape[0] != rewards.shape[0] + 1 or values.shape[1:] != rewards.shape[1:]:
        raise ValueError(
            f"values must have shape [T+1, ...] = {[rewards.shape[0] + 1, *rewards.shape[1:]]}"
            f" for rewards {list(rewards.shape)}, got {list(values.shape)}"
        )
    if dones.shape[0] != rewards.shape[0]:
        raise ValueError(f"dones must have T = {rewards.shape[0]} rows, got {list(dones.shape)}")
    not_done = 1.0 - dones.to(rewards.dtype)
    while not_done.dim() < rewards.dim():
        not_done = not_done.unsqueeze(-1)
    not_done = not_done.expand_as(rewards)  # [T, B, ...]
    delta = rewards + gamma * values[1:] * not_done - values[:-1]  # eq. 27, [T, B, ...]
    advantages = torch.zeros_like(rewards)  # [T, B, ...]
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = delta[t] + gamma * lam * not_done[t] * running  # eq. 26, backwards
        advantages[t] = running
    return advantages, advantages + values[:-1]


def smdp_gae(
    rewards: Tensor,
    values: Tensor,
    decision: Tensor,
    dones: Tensor,
    gamma: float,
    lam: float,
    lam_per_second: bool = False,
) -> tuple[Tensor, Tensor]:
    """GAE over decision points (semi-MDP; ours, docs/training-notes.md *Decision points*).

    ``rewards [T, B, N]`` per step, ``values [T, B, N]`` read only where ``decision [T, B, N]``
    is true (V at the agent's decision steps), ``dones [T, B]`` episode ended with step t
    (terminal: nothing is bootstrapped past it). For a decision at step t_k whose agent
    next decides at t_{k+1} (or whose episode ends first, at t_{k+1} = end + 1, V = 0):

        R_k     = sum_{t = t_k}^{t_{k+1} - 1} gamma^{t - t_k} r_t   (rewards between decisions)
        delta_k = R_k + gamma^{Dt_k} V(t_{k+1}) - V(t_k)             (eq. 27 per decision)
        A_k     = delta_k + gamma^{Dt_k} lam_k A_{k+1}               (eq. 26 per decision)

    with Dt_k = t_{k+1} - t_k

    with lam_k = lam (``lam_per_second=False``: lambda per decision) or lam^{Dt_k} (per
    second). With lam = 1 both equal the per-step :func:`gae` at the decision steps for any
    values in between; with lam_k = lam^{Dt_k} they equal it whenever the per-step values
    between decisions satisfy V_t = r_t + gamma V_{t+1} (tests/test_gae.py). Rewards before
    an agent's first decision are credited to nothing. Returns ``(advantages, returns =
    advantages + values)`` ``[T, B, N]`` (float64), meaningful only where ``decision``.
    """
    if values.shape != rewards.shape or decision.shape != rewards.shape:
        raise ValueError(
            f"values and decision must have the shape of rewards {list(rewards.shape)}, "
            f"got {list(values.shape)} and {list(decision.shape)}"
        )
    if dones.shape != rewards.shape[:2]:
        raise ValueError(
            f"dones must have shape {list(rewards.shape[:2])}, got {list(dones.shape)}"
        )
    r, v = rewards.double(), values.double()
    zero = torch.zeros_like(r[0])  # [B, N]
    acc, disc, lam_acc = zero.clone(), torch.ones_like(zero), torch.ones_like(zero)
    v_next, a_next = zero.clone(), zero.clone()
    advantages = torch.zeros_like(r)  # [T, B, N]
    for t in range(r.shape[0] - 1, -1, -1):
        end = dones[t].unsqueeze(-1).expand_as(zero)  # episode ends after step t: terminal
        acc, disc, lam_acc = (torch.where(end, zero, acc), torch.where(end, 1.0, disc),
                              torch.where(end, 1.0, lam_acc))  # fmt: skip
        v_next, a_next = torch.where(end, zero, v_next), torch.where(end, zero, a_next)
        ret = r[t] + gamma * acc  # R from t to the next decision (excl.)
        discount = gamma * disc  # gamma^{t_next - t}
        lam_k = lam * lam_acc if lam_per_second else torch.full_like(zero, lam)
        adv = ret + discount * v_next - v[t] + discount * lam_k * a_next
        d = decision[t]
        advantages[t] = torch.where(d, adv, 0.0)
        acc, disc = torch.where(d, zero, ret), torch.where(d, 1.0, discount)
        lam_acc = torch.where(d, 1.0, lam * lam_acc)
        v_next, a_next = torch.where(d, v[t], v_next), torch.where(d, adv, a_next)
    return advantages, advantages + torch.where(decision, v, 0.0)

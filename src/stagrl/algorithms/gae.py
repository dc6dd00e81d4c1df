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

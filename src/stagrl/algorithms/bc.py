"""Behaviour cloning on decision points: the imitation warm start before PPO (ours).

The rollout is a :class:`~.decisions.DecisionRollout` whose ``actions`` are the teacher's
labels at each decision (whoever acted). The actor minimises the cross-entropy of the
labels (replaying each decision from its stored state, as PPO does); the critic fits the
returns of the behaviour policy (eq. 30's first term), so PPO starts with a value function
of the policy it starts from. docs/training-notes.md, *Imitation warm start*.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from stagrl.algorithms.decisions import DecisionRollout
from stagrl.algorithms.ppo import (
    Means,
    PPOConfig,
    ValueNormalizer,
    adam_step,
    log_prob_entropy,
    value_loss,
)
from stagrl.models.stgga_packed import replay_logits


def bc_loss(logits: Tensor, labels: Tensor) -> dict[str, Tensor]:
    """``loss_bc`` = mean -log pi(label); ``agreement`` = share of rows whose most likely
    action is the label. ``logits [B, 1, K+1]`` (masked), ``labels [B]``."""
    logp, _ = log_prob_entropy(logits, labels.unsqueeze(1))  # [B, 1]
    agree = (logits.argmax(-1).squeeze(1) == labels).to(logp.dtype)
    return {"loss_bc": -logp.mean(), "agreement": agree.mean()}


def bc_update(
    rollout: DecisionRollout,
    actor: nn.Module,
    critic: nn.Module,
    actor_optim: torch.optim.Optimizer,
    critic_optim: torch.optim.Optimizer,
    value_norm: ValueNormalizer,
    generator: torch.Generator,
    cfg: PPOConfig,
) -> dict[str, float]:
    """``cfg.epochs`` passes of cross-entropy on the labels (actor) and value regression on
    ``rollout.graph_returns`` (critic), ``cfg.num_minibatches`` shuffled parts each. Returns
    the mean terms; ``bc/agreement`` is scored in the first pass, each decision before the
    actor has been trained on it (what it would do on fresh observations)."""
    means = Means()

    def step(net: nn.Module, optim: torch.optim.Optimizer, loss: Tensor) -> None:
        adam_step(net, optim, loss, cfg.max_grad_norm, "in the imitation update")

    actor.train()
    critic.train()
    fresh = 0.0
    for epoch in range(cfg.epochs):
        for obs, states, resets, idx in rollout.actor_minibatches(cfg.num_minibatches, generator):
            logits = replay_logits(actor, obs, states, resets)  # [B, 1, K+1]
            terms = bc_loss(logits, rollout.actions[idx])
            if epoch == 0:
                fresh += float(terms["agreement"]) * idx.numel()
            step(actor, actor_optim, terms["loss_bc"])
            means.add({"loss_bc": terms["loss_bc"]})
        for chunks, idx in rollout.critic_minibatches(cfg.num_minibatches, generator):
            values = torch.cat([critic(obs) for obs in chunks])  # [B, N], rows as idx
            targets = value_norm.normalize(rollout.graph_returns[idx])
            terms = value_loss(values, targets, rollout.graph_decides[idx])
            step(critic, critic_optim, terms["loss_value"])
            means.add(terms)
    out = means.result()
    out["bc/agreement"] = fresh / max(rollout.num_decisions, 1)
    return out

"""Imitation of a centralised matching by an edge scorer (DAgger labels; ours).

The scorer's bids ``s [G, N, K]`` (s; ``-inf``: no bid) of each *group* (one env at one
step) are trained so that the consensus auction they feed picks the teacher's pairs. A
label is the task id the teacher gives each agent (``-1``: none, or a task the agent
cannot bid on). Two cross-entropies on ``s / temperature``:

- *row*: each labelled agent, over its own biddable slots: the teacher's task should be
  the agent's best bid (it bids on it first);
- *column*: each labelled task, over the agents of the group that bid on it: the
  teacher's agent should bid highest (it wins the consensus on it).

An auction resolves a task among agents by their bids on it, so the row term alone (which
is blind to one agent's offset against another's) does not suffice; the column term is
what makes scores comparable across agents. Terms above :data:`CE_CAP` nats are left out:
the teacher's pair is then one the rule's bids rank far below another (most often a pair
whose service would not end before the horizon, ``FINISH_PENALTY``), which no bounded
residual should chase.

:class:`ScorerData` holds the rows of the rollout's groups (the agents that bid) with each
row's observation, recurrent state, base bid and label; :func:`scorer_bc_update` replays
them from their stored states, as :mod:`stagrl.algorithms.bc` does for the actor.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stagrl.algorithms.ppo import Means, PPOConfig, adam_step

MASKED = -1.0e9  # in place of -inf before a softmax: no NaN gradients
# a term above this many nats is left out (zero gradient): the label is beyond what a
# residual of a few temperatures can reach, e.g. a pair the rule's finish penalty sinks
CE_CAP = 30.0


def scorer_loss(
    scores: Tensor, ids: Tensor, labels: Tensor, temperature: float
) -> dict[str, Tensor]:
    """Row and column cross-entropies (module docstring). ``scores [G, N, K]`` (s,
    ``-inf``: no bid), ``ids [G, N, K]`` the slots' task ids, ``labels [G, N]`` the
    teacher's task id per agent (-1 none; a label must be one of the agent's biddable ids). Returns
    ``loss_bc`` (row + column), ``loss_row``, ``loss_col`` and the diagnostics
    ``agreement_row`` (labelled agents whose best bid is the label) and
    ``agreement_col`` (labelled tasks whose best bidder is the teacher's agent) and
    ``beyond_cap`` (labelled agents with a term left out)."""
    g, n, k = scores.shape
    if ids.shape != scores.shape or labels.shape != (g, n):
        raise ValueError(
            f"scores, ids must be [G, N, K] and labels [G, N]; got {list(scores.shape)}, "
            f"{list(ids.shape)}, {list(labels.shape)}"
        )
    ok = torch.isfinite(scores)  # [G, N, K]
    z = torch.where(ok, scores / temperature, torch.full_like(scores, MASKED))  # [G, N, K]
    hit = ok & (ids == labels.unsqueeze(-1)) & (labels >= 0).unsqueeze(-1)  # [G, N, K]
    rows = hit.any(-1)  # [G, N] labelled agents
    zero = scores.new_zeros(())
    if not bool(rows.any()):
        keys = ("loss_bc", "loss_row", "loss_col", "agreement_row", "agreement_col")
        return {key: zero for key in (*keys, "beyond_cap")}
    # row: -log softmax over the agent's slots at the label's slot
    logp_row = torch.log_softmax(z, -1)  # [G, N, K]
    row_terms = -(logp_row * hit).sum(-1)[rows]  # [R]
    best = z.argmax(-1)  # [G, N]
    agree_row = hit.gather(-1, best.unsqueeze(-1)).squeeze(-1)[rows].float()
    # column: for labelled agent i's task, every agent j's bid on it
    same = ok.unsqueeze(1) & (ids.unsqueeze(1) == labels[:, :, None, None])  # [G, I, J, K]
    col = torch.where(same, z.unsqueeze(1), torch.full_like(same, MASKED, dtype=z.dtype))
    col = col.amax(-1)  # [G, I, J] (ids are distinct within an agent's slots)
    logp_col = torch.log_softmax(col, -1)  # [G, I, J]
    own = torch.eye(n, dtype=torch.bool, device=scores.device).unsqueeze(0)  # [1, I, J]
    col_terms = -(logp_col * own).sum(-1)[rows]  # [R]
    agree_col = (col.argmax(-1) == torch.arange(n, device=scores.device))[rows].float()
    kept_row, kept_col = row_terms <= CE_CAP, col_terms <= CE_CAP
    loss_row = (row_terms * kept_row).sum() / kept_row.sum().clamp(min=1)
    loss_col = (col_terms * kept_col).sum() / kept_col.sum().clamp(min=1)
    return {
        "loss_bc": loss_row + loss_col,
        "loss_row": loss_row,
        "loss_col": loss_col,
        "agreement_row": agree_row.mean(),
        "agreement_col": agree_col.mean(),
        "beyond_cap": 1.0 - (kept_row & kept_col).float().mean(),
    }


@dataclass
class ScorerData:
    """The bidding rows of a rollout's stored groups. Per row: ``group [R]`` and ``agent
    [R]`` (its place), ``obs`` (the scorer's inputs, ``[R, ...]``), ``state`` (the
    scorer's recurrent state before the step, ``[R, ...]``), ``base [R, K]`` the rule's
    bids (``-inf``: none), ``labels [R]`` the teacher's task id, ``ready [R]`` the agent's
    own service left (s); ``num_groups`` groups,
    ``num_agents`` agents per group."""

    group: Tensor
    agent: Tensor
    obs: dict[str, Tensor]
    state: dict[str, Tensor]
    base: Tensor
    labels: Tensor
    ready: Tensor
    num_groups: int
    num_agents: int

    @property
    def num_rows(self) -> int:
        return int(self.group.numel())

    def minibatches(self, count: int, generator: torch.Generator):
        """``count`` shuffled parts of the groups; yields each part's row indices."""
        order = torch.randperm(self.num_groups, generator=generator)
        owner = torch.empty(self.num_groups, dtype=torch.long)
        owner[order] = torch.arange(self.num_groups) % count
        part = owner[self.group]  # [R]
        for i in range(count):
            rows = (part == i).nonzero().squeeze(-1)
            if rows.numel():
                yield rows

    def scores(self, scorer: nn.Module, rows: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(scores, ids, labels)`` of the groups of ``rows`` in the ``[G, N, K]`` layout
        of :func:`scorer_loss` (agents that did not bid are padding)."""
        obs = {key: v[rows].unsqueeze(1) for key, v in self.obs.items()}  # [R, 1, ...]
        state = {key: v[rows].unsqueeze(1) for key, v in self.state.items()}
        base = self.base[rows]  # [R, K]
        f, _ = scorer(obs, state, base.unsqueeze(1), self.ready[rows].unsqueeze(1))  # [R, 1, K]
        bid = torch.where(torch.isfinite(base), base + f.squeeze(1), base)  # [R, K]
        groups, local = torch.unique(self.group[rows], return_inverse=True)
        g, n, k = groups.numel(), self.num_agents, base.shape[1]
        scores = bid.new_full((g, n, k), -torch.inf)
        ids = torch.full((g, n, k), -1, dtype=torch.long)
        labels = torch.full((g, n), -1, dtype=torch.long)
        where = (local, self.agent[rows])
        scores = scores.index_put(where, bid)
        ids[where] = self.obs["task_id"][rows]
        labels[where] = self.labels[rows]
        return scores, ids, labels


def scorer_bc_update(
    data: ScorerData,
    scorer: nn.Module,
    optim: torch.optim.Optimizer,
    generator: torch.Generator,
    cfg: PPOConfig,
) -> dict[str, float]:
    """``cfg.epochs`` passes of :func:`scorer_loss` over ``cfg.num_minibatches`` shuffled
    parts of the groups, one Adam step per part. Returns the mean terms; the agreements
    are those of the first pass (before the scorer has been trained on each group)."""
    means, fresh = Means(), Means()
    temperature = scorer.cfg.temperature
    scorer.train()
    for epoch in range(cfg.epochs):
        for rows in data.minibatches(cfg.num_minibatches, generator):
            terms = scorer_loss(*data.scores(scorer, rows), temperature)
            if epoch == 0:
                fresh.add({f"bc/{k}": v for k, v in terms.items() if not k.startswith("loss")})
            if terms["loss_bc"].requires_grad:
                adam_step(scorer, optim, terms["loss_bc"], cfg.max_grad_norm, "in the update")
            means.add({k: v for k, v in terms.items() if k.startswith("loss")})
    scorer.eval()
    return {**means.result(), **fresh.result()}

"""The edge scorer on packed edges: the same scores, only where a bid carries them.

:class:`PackedScorer` runs :class:`~stagrl.models.stgga_scorer.STGGAScorer` for
evaluation (no gradients). Its encoder (eq. 11-18 and the GRU, eq. 18-21) is
:class:`~stagrl.models.stgga_packed.PackedSTGGA`'s, run on every agent every step (the
recurrent state of an agent that does not bid still advances); its edge head runs only on
the *live* edges, the (agent, slot) pairs that carry a base bid (``base`` finite), the
only ones whose score the reference does not zero. On those P edges:

- the bid features are taken per edge, the agent's best bid and bid count by segment
  max and count over its own live edges (:func:`~stagrl.models.stgga_scorer.bid_features`);
- the head's first layer is folded into the encoder's bias-free projections, exact since
  ``W1 [h || W_m h_k || W_e E_ik || W_c c_ik || b] = W1_h h + (W1_m W_m) h_k +
  (W1_e W_e) E_ik + (W1_c W_c) c_ik + W1_b b``, with ``W1_h h`` computed once per agent.

The scores agree with the reference to float32 rounding (the folds change the order of
additions; ``tests/test_scorer_packed.py`` holds them within 1e-4 and the auction's
assignments equal). State: :class:`PackedSTGGA`'s layout, not the reference's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from stagrl.env.observation import CLAIM_FEATURES, EDGE_FEATURES, TASK_FEATURES
from stagrl.models.stgga_packed import PackedSTGGA
from stagrl.models.stgga_scorer import LATE_BID, STGGAScorer


class PackedScorer:
    """Packed inference step of ``scorer`` (module docstring). The folded weights are taken
    when it is built: build a new one after the scorer's weights change."""

    def __init__(self, scorer: STGGAScorer) -> None:
        if not isinstance(scorer, STGGAScorer):
            raise ValueError(f"scorer must be an STGGAScorer, got {type(scorer).__name__}")
        self.scorer = scorer
        self.encoder = PackedSTGGA(scorer.actor)
        actor, cfg = scorer.actor, scorer.cfg
        with torch.no_grad():
            first = scorer.edge_head[0].weight  # [d, width]
            hid, d = cfg.gru_hidden, cfg.hidden
            self.w_h = first[:, :hid]  # [d, H]
            at = hid
            slot = [first[:, at : at + d] @ actor.w_m.weight]  # [d, 5]
            at += d
            slot.append(first[:, at : at + d] @ actor.w_e.weight)  # [d, 3 (+1)]
            at += d
            if cfg.intent:
                slot.append(first[:, at : at + d] @ actor.w_c.weight)  # [d, 3]
                at += d
            slot.append(first[:, at:])  # [d, BID_FEATURES]
            self.w_slot = torch.cat(slot, 1)  # [d, F]
            self.b1 = scorer.edge_head[0].bias

    def initial_state(self, batch: int, num_agents: int) -> dict[str, Tensor]:
        return self.encoder.initial_state(batch, num_agents)

    def _bid_features(
        self, bid: Tensor, row: Tensor, ready: Tensor, in_service: Tensor, rows: int
    ) -> Tensor:
        """``[P, BID_FEATURES]`` of the live edges' base bids ``bid [P]`` (agent row ``row``
        [P]), as :func:`~stagrl.models.stgga_scorer.bid_features` gives them."""
        scale = self.scorer.time_scale
        late = bid < LATE_BID
        bid = torch.where(late, bid - LATE_BID * 2, bid)  # the penalty out
        best = bid.new_full((rows,), -torch.inf).scatter_reduce(0, row, bid, "amax")  # [BN]
        gap = bid - best.index_select(0, row)  # [P] <= 0
        count = torch.bincount(row, minlength=rows).to(bid.dtype).index_select(0, row)
        return torch.stack(
            [
                (bid / scale).clamp(-4.0, 4.0),
                late.to(bid.dtype),
                (gap / scale).clamp(-4.0, 0.0),
                count / 8.0,
                ready.index_select(0, row) / scale,
                in_service.index_select(0, row).to(bid.dtype),
            ],
            -1,
        )  # [P, 6], stgga_scorer.BID_FEATURES

    @torch.no_grad()
    def step(
        self, obs: dict[str, Tensor], state: dict[str, Tensor], base: Tensor, ready: Tensor
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``(f [B, N, K] seconds, new_state)``: :meth:`STGGAScorer.forward`'s residual on
        the bids ``base [B, N, K]`` (``-inf``: none) and service left ``ready [B, N]`` (s)."""
        scorer, cfg = self.scorer, self.scorer.cfg
        mask = obs["task_mask"]  # [B, N, K]
        b, n, k = mask.shape
        if base.shape != (b, n, k) or ready.shape != (b, n):
            raise ValueError(
                f"base must be [B, N, K] = {[b, n, k]} and ready [B, N], got "
                f"{list(base.shape)} and {list(ready.shape)}"
            )
        enc = dict(obs)
        # eq. 11-21 only: no row is free, so the actor's policy head is skipped
        idle = torch.ones((b, n, 1), dtype=torch.bool)
        enc["action_mask"] = torch.cat([idle, mask], -1)
        enc["free"] = torch.zeros((b, n), dtype=torch.bool)
        _logits, new_state = self.encoder.step(enc, state)
        f = base.new_zeros((b, n, k))  # [B, N, K]
        flat = (torch.isfinite(base) & mask).reshape(-1).nonzero().squeeze(-1)  # [P]
        if flat.numel() == 0:
            return f, new_state
        bn = b * n
        row = flat // k  # [P] agent row e * N + i
        h = new_state["gru"].reshape(bn, -1)  # [BN, H]

        def take(key: str, width: int) -> Tensor:
            return obs[key].reshape(-1, width).index_select(0, flat)

        parts = [take("tasks", TASK_FEATURES), take("edges", EDGE_FEATURES)]
        if cfg.relay:
            parts.append(obs["relayed"].reshape(-1).index_select(0, flat).unsqueeze(-1).float())
        if cfg.intent:
            parts.append(take("claims", CLAIM_FEATURES))
        bid = base.reshape(-1).index_select(0, flat)  # [P]
        in_service = obs["in_service"].reshape(bn)
        parts.append(self._bid_features(bid, row, ready.reshape(bn), in_service, bn))
        # the edge head's first layer, folded (module docstring); W1_h h once per bidding agent
        agents, local = torch.unique_consecutive(row, return_inverse=True)  # [A], [P]
        on_h = F.linear(h.index_select(0, agents), self.w_h, self.b1)  # [A, d]
        x = F.relu(on_h.index_select(0, local) + F.linear(torch.cat(parts, -1), self.w_slot))
        head = scorer.edge_head
        out = head[4](F.relu(head[2](x))).squeeze(-1)  # [P]
        f.view(-1)[flat] = out * cfg.temperature
        return f, new_state

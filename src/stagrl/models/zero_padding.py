"""The STGGA actor's zero-padding ablation (``ActorConfig(masking=False)``, Table 4): a
fixed-width zero-padded input instead of the masked softmax over the observed slots. The
observed slots are packed into ``pad_width`` slots on the way in and mapped back on the
way out; :class:`~stagrl.models.stgga.STGGAActor` runs the same layers on either."""

from __future__ import annotations

import torch
from torch import Tensor

MASKED_LOGIT = -1e9  # exp() underflows to exactly 0 in float32; finite, so no NaN gradients


def pack_slots(slots: dict[str, Tensor | None], width: int) -> dict[str, Tensor | None]:
    """The zero-padding ablation's input: the first ``width`` observed slots of the actor's
    ``[BN, K, *]`` slot inputs (nearest first by the env contract) packed into ``width``
    zero-padded slots, every one attended (``mask`` all true), with ``rank`` [BN, K]
    (each slot's position among the observed ones) and ``kept`` [BN, K]."""
    mask = slots["mask"]
    bn, k = mask.shape
    rank = mask.long().cumsum(-1) - 1  # [BN, K] position among observed slots
    kept = mask & (rank < width)  # [BN, K]
    dest = torch.where(kept, rank, width)  # [BN, K]; width = sink column, dropped later

    def pack(x: Tensor, fill: float | int | bool) -> Tensor:
        out = x.new_full((bn, width + 1, *x.shape[2:]), fill)
        index = dest.view(bn, k, *([1] * (x.dim() - 2))).expand_as(x)
        return out.scatter(1, index, x)[:, :width]

    amask, claims = slots["amask"], slots["claims"]
    ids = pack(slots["ids"], -1)  # [BN, P]
    return {
        "tasks": pack(slots["tasks"], 0.0),  # [BN, P, 5]
        "edges": pack(slots["edges"], 0.0),  # [BN, P, 3]
        "claims": pack(claims, 0.0) if claims is not None else None,  # [BN, P, 3]
        "ids": ids,
        "amask": torch.cat([amask[:, :1], pack(amask[:, 1:] & kept, False)], -1),
        "mask": torch.ones_like(ids, dtype=torch.bool),  # [BN, P]
        "rank": rank,
        "kept": kept,
    }


def unpack_slots(
    rank: Tensor, kept: Tensor, logits: Tensor, alpha: Tensor, g: Tensor, scale: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`pack_slots` undone: the packed slots' logits [BN, P+1], alpha and scale
    [BN, heads, P] and gates [BN, P, d'] mapped back to the env's K slots (``rank``,
    ``kept`` [BN, K]); dropped slots are masked (logits) or zero."""
    (bn, k), (heads, s) = rank.shape, alpha.shape[1:]
    src = rank.clamp(0, max(s - 1, 0))  # [BN, K]
    slot_logits = logits[:, 1:].gather(1, src).masked_fill(~kept, MASKED_LOGIT)
    out = torch.cat([logits[:, :1], slot_logits], -1)  # [BN, K+1]
    heads_src = src.unsqueeze(1).expand(bn, heads, k)  # [BN, heads, K]
    kept_h = kept.unsqueeze(1)
    attention = alpha.gather(2, heads_src) * kept_h
    scale_out = scale.gather(2, heads_src) * kept_h
    gate_src = src.unsqueeze(-1).expand(bn, k, g.shape[-1])
    return out, attention, g.gather(1, gate_src) * kept.unsqueeze(-1), scale_out  # [BN, K, d']

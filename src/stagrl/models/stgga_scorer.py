"""STGGA as an edge scorer: one score per (agent, slot) of the star graph (ours).

:class:`STGGAScorer` keeps the actor's encoder (eq. 11-18: spatial attention over the
star graph, the temporal gate, the GRU) and replaces its pointer head by an *edge head*
that scores every slot of every agent, free agents *and* agents in service (the actor's
head scores only the free ones). The edge head is an MLP on::

    [h_i (GRU state, eq. 18-21) || W_m h_k || W_e E_ik || W_c claims_ik || bid features]

where the bid features are what the agent knows of the rule's own bid on the slot
(``base``, ``auction-cover``'s bid, and ``ready``, its own seconds of service left):
the bid / time scale (the finish penalty taken out), whether the penalty applies, its gap
to the agent's best bid, the agent's number of bids / 8, its service left / time scale,
and whether it is in service. The output is a residual in seconds::

    f [B, N, K] = temperature * edge_head(...)     (0 at padding and where base = -inf)

The head's last layer starts at exactly 0, so an untrained scorer adds nothing to the
bids it is added to (``stagrl-auction``: whose episodes it then reproduces bit for bit).
``temperature`` (s) is the unit of one output: the imitation loss
(:mod:`stagrl.algorithms.scorer_bc`) divides the scores by it.

Inputs: the actor's (``stgga.py`` module docstring; ``action_mask`` and ``free`` are not
read) plus ``base [B, N, K]`` and ``ready [B, N]``. Recurrent state: the actor's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stagrl.config import ScenarioConfig
from stagrl.env.observation import CLAIM_FEATURES, EDGE_FEATURES
from stagrl.env.rules import Kinematics
from stagrl.models.stgga import ActorConfig, STGGAActor
from stagrl.utils import doc_field, is_num

BID_FEATURES = 6  # see the module docstring
LATE_BID = -5.0e4  # a base bid below this carries the finish penalty (matching.FINISH_PENALTY)


@dataclass(frozen=True)
class ScorerConfig(ActorConfig):
    """:class:`~stagrl.models.stgga.ActorConfig` of the scorer's encoder plus its unit.
    The policy-head options (``prior``, ``commit``, ``yield_claimed``, ``slack``,
    ``finish``) must stay off: the edge head replaces the policy head."""

    temperature: float = doc_field(
        "seconds of bid per unit of edge-head output; the imitation loss's softmax temperature",
        default=10.0,
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        t = self.temperature
        self.need(is_num(t) and 0 < t < 1e4, f"temperature must be seconds in (0, 1e4), got {t!r}")
        for key in ("prior", "commit", "yield_claimed", "slack", "finish"):
            self.need(not getattr(self, key), f"{key} must be off for a scorer (no policy head)")
        self.need(self.masking, "masking must be on for a scorer (one score per observed slot)")
        self.need(self.edge_features, "edge_features must be on for a scorer (the edge head)")

    def actor_config(self) -> ActorConfig:
        fields = {k: v for k, v in self.to_dict().items() if k != "temperature"}
        return ActorConfig.from_dict(fields)


def bid_features(base: Tensor, ready: Tensor, in_service: Tensor, time_scale: float) -> Tensor:
    """``[B, N, K, BID_FEATURES]`` (module docstring) from ``base [B, N, K]`` (s, ``-inf``:
    no bid), ``ready [B, N]`` (s) and ``in_service [B, N]``; 0 where there is no bid."""
    if base.shape[-1] == 0:
        return base.new_zeros((*base.shape, BID_FEATURES))
    live = torch.isfinite(base)  # [B, N, K]
    late = live & (base < LATE_BID)
    bid = torch.where(live, base, torch.zeros_like(base))
    bid = torch.where(late, bid - LATE_BID * 2, bid)  # the penalty out (FINISH_PENALTY = 1e5)
    best = torch.where(live, bid, torch.full_like(bid, -torch.inf)).amax(-1, keepdim=True)
    gap = torch.where(live, bid - best, torch.zeros_like(bid))  # <= 0
    count = live.sum(-1, keepdim=True).to(bid.dtype).expand_as(bid)
    feats = torch.stack(
        [
            (bid / time_scale).clamp(-4.0, 4.0),
            late.to(bid.dtype),
            (gap / time_scale).clamp(-4.0, 0.0),
            count / 8.0,
            (ready / time_scale).unsqueeze(-1).expand_as(bid),
            in_service.to(bid.dtype).unsqueeze(-1).expand_as(bid),
        ],
        -1,
    )  # [B, N, K, F]
    return feats * live.unsqueeze(-1).to(bid.dtype)


class STGGAScorer(nn.Module):
    """Per-edge residual scores from the STGGA encoder (module docstring)."""

    def __init__(
        self, config: ScorerConfig | None = None, kinematics: Kinematics | None = None
    ) -> None:
        super().__init__()
        cfg = config if config is not None else ScorerConfig()
        if not isinstance(cfg, ScorerConfig):
            raise ValueError(f"config must be a ScorerConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.actor = STGGAActor(cfg.actor_config(), kinematics)
        self.time_scale = self.actor.kinematics.time_scale
        d = cfg.hidden
        width = cfg.gru_hidden + 2 * d + (d if cfg.intent else 0) + BID_FEATURES
        self.edge_head = nn.Sequential(
            nn.Linear(width, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 1)
        )
        nn.init.zeros_(self.edge_head[-1].weight)  # exactly no residual at the start
        nn.init.zeros_(self.edge_head[-1].bias)

    def initial_state(self, batch: int, num_agents: int) -> dict[str, Tensor]:
        return self.actor.initial_state(batch, num_agents)

    def forward(
        self,
        obs: dict[str, Tensor],
        state: dict[str, Tensor],
        base: Tensor,
        ready: Tensor,
        reset: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``(f [B, N, K] seconds, new_state)`` for the rule's bids ``base [B, N, K]``
        (``-inf``: none) and the agents' own service left ``ready [B, N]`` (s); ``f`` is 0
        where ``base`` is ``-inf`` (padding included)."""
        cfg = self.cfg
        mask = obs["task_mask"]  # [B, N, K]
        b, n, k = mask.shape
        if base.shape != (b, n, k) or ready.shape != (b, n):
            raise ValueError(
                f"base must be [B, N, K] = {[b, n, k]} and ready [B, N], got "
                f"{list(base.shape)} and {list(ready.shape)}"
            )
        enc = dict(obs)
        # eq. 11-18 only: no row is free, so the actor's policy head is skipped
        idle = torch.ones((b, n, 1), dtype=torch.bool, device=mask.device)
        enc["action_mask"] = torch.cat([idle, mask], -1)
        enc["free"] = torch.zeros((b, n), dtype=torch.bool, device=mask.device)
        _logits, new_state, _ = self.actor(enc, state, reset)
        h = new_state["gru"]  # [B, N, H], eq. 21
        valid = mask.unsqueeze(-1)
        edges = obs["edges"]
        if cfg.relay:
            edges = torch.cat([edges, obs["relayed"].unsqueeze(-1).to(edges.dtype)], -1)
        parts = [
            h.unsqueeze(2).expand(b, n, k, h.shape[-1]),
            self.actor.w_m(obs["tasks"].masked_fill(~valid, 0.0)),  # [B, N, K, d]
            self.actor.w_e(edges[..., : EDGE_FEATURES + int(cfg.relay)].masked_fill(~valid, 0.0)),
        ]
        if cfg.intent:
            claims = obs["claims"][..., :CLAIM_FEATURES].masked_fill(~valid, 0.0)
            parts.append(self.actor.w_c(claims))
        parts.append(bid_features(base, ready, obs["in_service"], self.time_scale))
        out = self.edge_head(torch.cat(parts, -1)).squeeze(-1)  # [B, N, K]
        live = torch.isfinite(base) & mask
        f = torch.where(live, out, torch.zeros_like(out))
        return f * cfg.temperature, new_state


def make_scorer(
    config: ScorerConfig | None = None, scenario: ScenarioConfig | None = None
) -> STGGAScorer:
    """Factory for trainers (as :func:`~stagrl.models.stgga.make_actor`)."""
    if scenario is not None and not isinstance(scenario, ScenarioConfig):
        raise ValueError(f"scenario must be a ScenarioConfig, got {type(scenario).__name__}")
    kinematics = Kinematics.of(scenario) if scenario is not None else None
    return STGGAScorer(config if config is not None else ScorerConfig(), kinematics)

"""STGGA as an edge scorer: one score per (agent, slot) of the star graph (ours).

:class:`STGGAScorer` keeps the actor's modules (eq. 11-19: spatial attention, the temporal
gate, the GRU, the pointer key/query) and reads its pointer as a score for every edge of
every agent's star graph, free agents *and* agents in service (the actor's policy head
scores only the free ones). The output is a residual in seconds::

    f [B, N, K] = temperature * gain * pointer(h_i, slot k)     (0 at padding)

``gain`` is a scalar parameter that starts at exactly 0, so an untrained scorer adds
nothing to the bids it is added to (``stagrl-auction``: auction-cover's own bid, whose
episodes it then reproduces bit for bit). ``temperature`` (s) is the unit of one logit:
the imitation loss (:mod:`stagrl.algorithms.scorer_bc`) divides the scores by it.

Inputs: the actor's (``stgga.py`` module docstring); ``action_mask`` and ``free`` are not
read (every observed slot is scored). Recurrent state: the actor's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stagrl.config import ScenarioConfig
from stagrl.env.rules import Kinematics
from stagrl.models.stgga import ActorConfig, STGGAActor
from stagrl.utils import doc_field, is_num


@dataclass(frozen=True)
class ScorerConfig(ActorConfig):
    """:class:`~stagrl.models.stgga.ActorConfig` of the scorer's modules plus its unit.
    The policy-head options (``prior``, ``commit``, ``yield_claimed``) must stay off: the
    bids, not the head, carry the rule."""

    slack: bool = doc_field(
        "give the pointer key each slot's slack (ActorConfig.slack)", default=True
    )
    finish: bool = doc_field(
        "give the pointer key the finish flag (ActorConfig.finish)", default=True
    )
    temperature: float = doc_field(
        "seconds of bid per unit of pointer score; the imitation loss's softmax temperature",
        default=10.0,
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        t = self.temperature
        self.need(is_num(t) and 0 < t < 1e4, f"temperature must be seconds in (0, 1e4), got {t!r}")
        for key in ("prior", "commit", "yield_claimed"):
            self.need(not getattr(self, key), f"{key} must be off for a scorer (the bids carry it)")
        self.need(self.masking, "masking must be on for a scorer (one score per observed slot)")

    def actor_config(self) -> ActorConfig:
        fields = {k: v for k, v in self.to_dict().items() if k != "temperature"}
        return ActorConfig.from_dict(fields)


class STGGAScorer(nn.Module):
    """Per-edge residual scores from the STGGA modules (module docstring)."""

    def __init__(
        self, config: ScorerConfig | None = None, kinematics: Kinematics | None = None
    ) -> None:
        super().__init__()
        cfg = config if config is not None else ScorerConfig()
        if not isinstance(cfg, ScorerConfig):
            raise ValueError(f"config must be a ScorerConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.actor = STGGAActor(cfg.actor_config(), kinematics)
        # the pointer's query starts at the default scale (the actor's starts near 0 for a
        # uniform policy); the residual is zero through the gain instead
        self.actor.query.reset_parameters()
        self.gain = nn.Parameter(torch.zeros(()))

    def initial_state(self, batch: int, num_agents: int) -> dict[str, Tensor]:
        return self.actor.initial_state(batch, num_agents)

    def forward(
        self, obs: dict[str, Tensor], state: dict[str, Tensor], reset: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``(f [B, N, K] seconds, new_state)``; ``f`` is 0 at padding slots."""
        mask = obs["task_mask"]  # [B, N, K]
        b, n, k = mask.shape
        every = dict(obs)
        # every observed slot is a choice of every agent: the pointer runs on all rows
        idle = torch.ones((b, n, 1), dtype=torch.bool, device=mask.device)
        every["action_mask"] = torch.cat([idle, mask], -1)
        every["free"] = torch.ones((b, n), dtype=torch.bool, device=mask.device)
        logits, new_state, _ = self.actor(every, state, reset)  # [B, N, K+1]
        pointer = logits[..., 1:]  # [B, N, K]; eq. 19's pointer (idle score dropped)
        f = torch.where(mask, pointer, torch.zeros_like(pointer)) * self.gain
        return f * self.cfg.temperature, new_state


def make_scorer(
    config: ScorerConfig | None = None, scenario: ScenarioConfig | None = None
) -> STGGAScorer:
    """Factory for trainers (as :func:`~stagrl.models.stgga.make_actor`)."""
    if scenario is not None and not isinstance(scenario, ScenarioConfig):
        raise ValueError(f"scenario must be a ScenarioConfig, got {type(scenario).__name__}")
    kinematics = Kinematics.of(scenario) if scenario is not None else None
    return STGGAScorer(config if config is not None else ScorerConfig(), kinematics)

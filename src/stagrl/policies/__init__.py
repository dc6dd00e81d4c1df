"""Allocators with one interface (``act(obs) -> actions``) and the name registry."""

from __future__ import annotations

from stagrl.config import ScenarioConfig
from stagrl.policies.auction import AuctionCoverPolicy, LeastCostReachCoverPolicy
from stagrl.policies.auction_learned import LearnedAuctionPolicy
from stagrl.policies.base import Policy, apply, check_supports
from stagrl.policies.cbba import CBBAPolicy
from stagrl.policies.clairvoyant import ClairvoyantFinishPolicy, ClairvoyantPolicy
from stagrl.policies.eta import HungarianETAPolicy
from stagrl.policies.greedy import (
    GreedyETAPolicy,
    GreedyIntentPolicy,
    GreedyPolicy,
    LeastCostReachPolicy,
    LeastCostReachRetargetPolicy,
    LeastSlackFinishPolicy,
    LeastSlackPolicy,
    LeastSlackReachPolicy,
    LeastSlackYieldPolicy,
)
from stagrl.policies.hungarian import (
    CommittedHungarianPolicy,
    DeadlineHungarianPolicy,
    HungarianPolicy,
)
from stagrl.policies.learned import (
    LearnedPolicy,
    MADDPGPolicy,
    MAPPOPolicy,
    STAGRLCompletePolicy,
    STAGRLFinishPolicy,
    STAGRLGeneralistPolicy,
    STAGRLOursPolicy,
    STAGRLPaperPolicy,
    STAGRLRelayPolicy,
    zoo_defaults,
)
from stagrl.policies.match_learned import LearnedMatchPolicy
from stagrl.policies.matching import JointMatchPolicy, MatchCoverPolicy
from stagrl.policies.rolling import RollingVRPTWPolicy

_CLASSES = (
    GreedyPolicy,
    GreedyIntentPolicy,
    GreedyETAPolicy,
    LeastSlackPolicy,
    LeastSlackYieldPolicy,
    LeastSlackFinishPolicy,
    LeastSlackReachPolicy,
    LeastCostReachPolicy,
    LeastCostReachRetargetPolicy,
    HungarianPolicy,
    DeadlineHungarianPolicy,
    CommittedHungarianPolicy,
    HungarianETAPolicy,
    CBBAPolicy,
    RollingVRPTWPolicy,
    ClairvoyantPolicy,
    ClairvoyantFinishPolicy,
    LearnedPolicy,
    STAGRLOursPolicy,
    STAGRLRelayPolicy,
    STAGRLFinishPolicy,
    STAGRLCompletePolicy,
    STAGRLGeneralistPolicy,
    STAGRLPaperPolicy,
    MAPPOPolicy,
    MADDPGPolicy,
    JointMatchPolicy,
    MatchCoverPolicy,
    LeastCostReachCoverPolicy,
    AuctionCoverPolicy,
    LearnedAuctionPolicy,
    LearnedMatchPolicy,
)
POLICIES: dict[str, type[Policy]] = {cls.name: cls for cls in _CLASSES}


def _learned_from_zoo() -> None:
    """The learned entries' default checkpoints: each one's zoo model (the one named after
    it in checkpoints/zoo.toml), None where the zoo has none."""
    defaults = zoo_defaults()
    for name, cls in POLICIES.items():
        if issubclass(cls, LearnedPolicy):
            cls.default_checkpoint = defaults.get(name)


_learned_from_zoo()


def default_policies(experimental: bool = False) -> list[str]:
    """Registered policies that can run with their defaults, in registry order; the
    ``experimental`` ones (probes, superseded allocators) only when asked for."""
    return [
        name
        for name, cls in POLICIES.items()
        if cls.available() and (experimental or not cls.experimental)
    ]


def make_policy(name: str, config: ScenarioConfig, **kwargs) -> Policy:
    """Instantiate the allocator registered as ``name`` (``ValueError`` if unknown)."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(sorted(POLICIES))}")
    return POLICIES[name](config, **kwargs)


__all__ = ["POLICIES", "Policy", "apply", "check_supports", "default_policies", "make_policy"]

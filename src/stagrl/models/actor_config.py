"""The STGGA actor's settings (:class:`ActorConfig`): sizes, the paper's modules and their
ablations, and our additions (intent, relay, the prior rule and its options); checked on
construction."""

from __future__ import annotations

from dataclasses import dataclass

from stagrl.env.rules import SlackRule
from stagrl.utils import ConfigBase, doc_field, is_num


@dataclass(frozen=True)
class ActorConfig(ConfigBase):
    """Hyper-parameters and ablation switches of :class:`STGGAActor`."""

    hidden: int = doc_field("d': width of agent/task/edge embeddings and of the gate g", default=64)
    heads: int = doc_field("M_head: attention heads (eq. 17)", default=4)
    head_dim: int = doc_field("d'': message width per head (eq. 17)", default=16)
    gru_hidden: int = doc_field("d_h: GRU hidden width (eq. 18-21)", default=64)
    negative_slope: float = doc_field("LeakyReLU slope in eq. 13", default=0.2)
    gate: bool = doc_field(
        "temporal gate (eq. 14-15); False = static GAT, e_hat = e_spa", default=True
    )
    edge_features: bool = doc_field(
        "use E_ik (eq. 12-13); False = distance-blind attention, edges unused", default=True
    )
    intent: bool = doc_field(
        "read obs['claims'] (neighbour intent, ours: not in the paper) in eq. 13 and the "
        "pointer head; False = the paper's observation only",
        default=True,
    )
    relay: bool = doc_field(
        "read obs['relayed'] (relayed information, ours: ScenarioConfig.relay_hops) as one "
        "more edge feature of E_ik; False = the edge width of eq. 12 (checkpoints without "
        "it load unchanged)",
        default=False,
    )
    slack: bool = doc_field(
        "give the pointer key each slot's slack (tau_rem minus the shortest flight time, "
        "/ the eq. 11 time scale, clipped to [-1, 1]) and whether it is reachable in time "
        "(ours: computed from eq. 11-12 and the scenario's v_max, a_max)",
        default=False,
    )
    prior: float = doc_field(
        "logit bonus on least-slack's action (a residual policy over the fixed rule, ours; "
        "needs intent); 0 = off, the network's logits alone",
        default=0.0,
    )
    prior_yield: bool = doc_field(
        "the prior follows least-slack-yield: no bonus for a task a heard agent is flying "
        "to, even when this agent is nearer (ours; env/rules.py intent_lost)",
        default=False,
    )
    yield_claimed: bool = doc_field(
        "no slot a heard agent is flying to can be chosen: first come, first served "
        "(ours; needs intent). A committed agent keeps its task (eq. 3), so such a choice "
        "always makes a conflict",
        default=False,
    )
    finish: bool = doc_field(
        "give the pointer key whether each slot's service would end before the horizon "
        "(obs['time_left'], ours), and let the prior prefer such slots as "
        "least-slack-finish does; False = no clock (checkpoints without it load unchanged)",
        default=False,
    )
    prior_reach: float = doc_field(
        "relayed slots within this many metres of the agent get the prior's bonus too, as "
        "least-slack-reach takes them (ours; needs relay and a prior); 0 = the prior on the "
        "agent's own slots only (checkpoints without it load unchanged)",
        default=0.0,
    )
    prior_flight_weight: float = doc_field(
        "the prior ranks the reachable slots by slack + this times the flight time, as "
        "least-cost-reach does (ours; needs a prior); 0 = least slack first (checkpoints "
        "without it load unchanged)",
        default=0.0,
    )
    commit: bool = doc_field(
        "idle is not an action where the prior's rule takes a slot: the network chooses "
        "which task, not whether to work (ours; needs a prior); False = idle always "
        "legal (checkpoints without it load unchanged)",
        default=False,
    )
    masking: bool = doc_field(
        "masked softmax over observed tasks; False = zero-padding ablation to pad_width slots",
        default=True,
    )
    pad_width: int = doc_field(
        "slots of the zero-padding ablation (masking=False); farther tasks are dropped",
        default=32,
    )

    def __post_init__(self) -> None:
        self.need_positive_ints("hidden", "heads", "head_dim", "gru_hidden", "pad_width")
        self.need_bools(
            "gate",
            "edge_features",
            "intent",
            "relay",
            "slack",
            "prior_yield",
            "yield_claimed",
            "finish",
            "commit",
            "masking",
        )
        prior = self.prior
        self.need(
            is_num(prior) and 0 <= prior < 1e3,
            f"prior must be a number in [0, 1000), got {prior!r}",
        )
        self.need(self.intent or not prior, "prior needs intent: least-slack reads obs['claims']")
        self.need(prior or not self.prior_yield, "prior_yield needs a prior (prior > 0)")
        reach = self.prior_reach
        self.need(
            is_num(reach) and 0 <= reach < 1e5,
            f"prior_reach must be a number of metres in [0, 100000), got {reach!r}",
        )
        self.need(
            not reach or (self.relay and prior),
            "prior_reach needs relay and a prior (relay=true, prior > 0)",
        )
        w = self.prior_flight_weight
        self.need(
            is_num(w) and 0 <= w < 1e3,
            f"prior_flight_weight must be a number in [0, 1000), got {w!r}",
        )
        self.need(not w or prior, "prior_flight_weight needs a prior (prior > 0)")
        self.need(prior or not self.commit, "commit needs a prior (prior > 0)")
        self.need(
            self.intent or not self.yield_claimed, "yield_claimed needs intent (obs['claims'])"
        )
        self.need(
            self.edge_features or not self.relay,
            "relay needs edge_features: the relayed flag is read as an edge feature",
        )
        slope = self.negative_slope
        self.need(
            isinstance(slope, int | float) and not isinstance(slope, bool) and 0 <= slope < 1,
            f"negative_slope must be a number in [0, 1), got {slope!r}",
        )

    def slack_rule(self) -> SlackRule:
        """The rule of the prior and of the ``slack``/``finish`` inputs: least-slack with
        the ``prior_*`` options (relayed slots, with relay, only within ``prior_reach``)."""
        reach = self.prior_reach if self.relay else None
        return SlackRule(self.prior_yield, self.finish, reach, self.prior_flight_weight)

"""What a local rule reads from one agent's observation (ours): flight time, slack, and
the neighbour-intent test of ``greedy-intent``. Pure tensor functions on the observation
slots, and :class:`SlackRule`, the least-slack family built from them: shared by the
fixed rules (``policies/greedy.py``) and the actor's slack inputs and least-slack prior
(``models/stgga.py``), so that both compute the same numbers and take the same slot."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from stagrl.config import ScenarioConfig


def flight_time(dist: Tensor, v_max: float, a_max: float) -> Tensor:
    """Shortest rest-to-rest flight time (s) over ``dist`` metres under the speed and
    acceleration limits (eq. 4-5): a trapezoidal speed profile, triangular when short."""
    ramp = v_max * v_max / a_max  # distance spent accelerating and braking at full speed
    return torch.where(dist >= ramp, dist / v_max + v_max / a_max, 2.0 * torch.sqrt(dist / a_max))


@dataclass(frozen=True)
class Kinematics:
    """The scenario constants that turn normalised slot features back into seconds."""

    time_scale: float  # eq. 11 normalisation of tau_rem: max(deadline_max, service_max)
    obs_radius: float  # eq. 12 normalisation of the distance
    v_max: float
    a_max: float

    @classmethod
    def of(cls, cfg: ScenarioConfig, obs: dict[str, Tensor] | None = None) -> Kinematics:
        """The scenario's constants; with ``obs`` that holds ``agent_kin`` (speed classes,
        ours), each agent's own ``v_max`` and ``a_max`` as ``[E, N, 1]`` tensors, which
        broadcast against the slots ``[E, N, K]``."""
        v_max, a_max = cfg.v_max, cfg.a_max
        if obs is not None and "agent_kin" in obs:
            kin = obs["agent_kin"]  # [E, N, 2] normalised by the scenario's v_max, a_max
            v_max, a_max = kin[..., :1] * cfg.v_max, kin[..., 1:] * cfg.a_max
        return cls(max(cfg.deadline_max, cfg.service_max), cfg.obs_radius, v_max, a_max)


def servable(obs: dict[str, Tensor]) -> Tensor:
    """``[E, N, K]`` the slots the agent may serve: every observed one, and with capability
    types (``obs["task_type"]``, ours) only the tasks of its own type."""
    mask = obs["task_mask"]
    if "task_type" not in obs:
        return mask
    return mask & (obs["task_type"] == obs["agent_type"].unsqueeze(-1))


def slot_flight_seconds(edges: Tensor, kin: Kinematics) -> Tensor:
    """``[..., K]`` shortest flight time (s) to each slot's task from the edge distance
    (eq. 12 denormalised), shared by :func:`slack_seconds` and :func:`finishes_in_time`."""
    return flight_time(edges[..., 2] * kin.obs_radius, kin.v_max, kin.a_max)


def slack_seconds(
    tasks: Tensor, edges: Tensor, kin: Kinematics, eta: Tensor | None = None
) -> Tensor:
    """``[..., K]`` slack of each slot (s): the task's remaining time ``tau_rem`` minus the
    shortest flight time to it. ``tasks`` ``[..., K, 5]`` (eq. 11), ``edges`` ``[..., K, 3]``
    (eq. 12); negative = unreachable before the deadline. ``eta``: the flight times when
    already computed (:func:`slot_flight_seconds`)."""
    eta = slot_flight_seconds(edges, kin) if eta is None else eta
    return tasks[..., 3] * kin.time_scale - eta


def finishes_in_time(
    tasks: Tensor, edges: Tensor, time_left: Tensor, kin: Kinematics, eta: Tensor | None = None
) -> Tensor:
    """``[..., K]`` slots whose service would end before the horizon if the agent flew
    there now (ours): shortest flight time plus ``tau_req`` within the time left.
    ``time_left`` ``[...]`` is ``obs["time_left"]`` (normalised like ``tau_rem``). A task
    still in service at the horizon is not completed (docs/scenario.md, *Metrics*).
    ``eta`` as in :func:`slack_seconds`."""
    eta = slot_flight_seconds(edges, kin) if eta is None else eta
    return eta + tasks[..., 2] * kin.time_scale <= time_left.unsqueeze(-1) * kin.time_scale


def relayed_beyond(relayed: Tensor, edges: Tensor, reach: float, kin: Kinematics) -> Tensor:
    """``[..., K]`` relayed slots (``relayed`` ``[..., K]``) whose task is more than
    ``reach`` metres from the agent (eq. 12 distance): what ``least-slack-reach`` and the
    actor's ``prior_reach`` leave out."""
    return relayed & (edges[..., 2] * kin.obs_radius > reach)


def intent_lost(claims: Tensor, yield_claimed: bool = False) -> Tensor:
    """``[..., K]`` slots ``greedy-intent`` leaves to a neighbour: a heard claimant is nearer,
    or a heard free neighbour is nearer (``claims`` ``[..., K, 3]`` =
    [claimed, lead, nearer_free], docs/scenario.md, *Neighbour intent*).

    ``yield_claimed`` (the ``-yield`` rules, ours): every slot a heard agent is flying to is
    lost, nearer or not. A committed agent keeps its task (eq. 3), so taking a claimed task
    from a farther claimant is always a conflict until one of them starts service."""
    claimed = claims[..., 0] > 0
    ahead = claimed if yield_claimed else claimed & (claims[..., 1] > 0)
    return ahead | (claims[..., 2] > 0)


def slot_cost(slack: Tensor, eta: Tensor, flight_weight: float) -> Tensor | None:
    """``[..., K]`` the order ``least-cost-reach`` ranks reachable slots by (ours): the
    slack plus ``flight_weight`` times the flight time ``eta`` (s); None when the weight is
    0 (the slack itself: least slack first). A far task must be that much more urgent to be
    taken first, since every second of flight is a second the agent serves no one."""
    return slack + flight_weight * eta if flight_weight else None


def least_slack_slot(
    allowed: Tensor, slack: Tensor, prefer: Tensor | None = None, cost: Tensor | None = None
) -> Tensor:
    """``[...]`` least-slack's action: 1 + the allowed slot with the least non-negative
    slack, 0 (idle) when there is none. ``allowed`` and ``slack`` ``[..., K]``.

    ``prefer`` ``[..., K]`` (ours, ``least-slack-finish``): where some such slot is also
    preferred, the least-slack one of those instead. ``cost`` ``[..., K]`` (ours,
    :func:`slot_cost`): the reachable slot (slack >= 0) with the least cost instead of the
    least slack."""
    if allowed.shape[-1] == 0:
        return torch.zeros(allowed.shape[:-1], dtype=torch.long, device=allowed.device)
    ok = allowed & (slack >= 0)
    if prefer is not None:
        both = ok & prefer
        ok = torch.where(both.any(-1, keepdim=True), both, ok)
    best = (slack if cost is None else cost).masked_fill(~ok, float("inf")).argmin(-1)
    return torch.where(ok.any(-1), best + 1, 0)


@dataclass(frozen=True)
class SlackRule:
    """The least-slack family (ours) as one rule, read by the fixed allocators
    (``policies/greedy.py``: ``least-slack`` ... ``least-cost-reach``) and by the actor's
    least-slack prior (``ActorConfig.prior_*``, ``models/stgga.py``), so both take the
    same slot.

    Of the observed slots greedy-intent allows (:func:`intent_lost`) and the agent can
    still reach before the deadline, the one with the least slack (tau_rem minus the
    shortest flight time); idle when there is none. Options: ``yield_claimed`` (the
    ``-yield`` rules: leave every slot a heard agent flies to), ``finish`` (prefer the
    slots whose service ends before the horizon), ``reach`` (with relay: relayed slots
    taken only within this many metres, 0 = none of them; None = relayed slots are taken
    as the agent's own) and ``flight_weight`` (rank by :func:`slot_cost` instead of the
    slack alone)."""

    yield_claimed: bool = False
    finish: bool = False
    reach: float | None = None
    flight_weight: float = 0.0

    def estimates(
        self, tasks: Tensor, edges: Tensor, kin: Kinematics, time_left: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """``[..., K]`` per slot: the flight time (s), the slack (s) and, with ``finish``,
        whether the service can end before the horizon (else None). ``tasks``, ``edges``
        and ``time_left`` as in :func:`slack_seconds` and :func:`finishes_in_time`."""
        eta = slot_flight_seconds(edges, kin)
        slack = slack_seconds(tasks, edges, kin, eta)
        prefer = finishes_in_time(tasks, edges, time_left, kin, eta) if self.finish else None
        return eta, slack, prefer

    def allowed(
        self, slots: Tensor, claims: Tensor, relayed: Tensor | None, edges: Tensor, kin: Kinematics
    ) -> Tensor:
        """``[..., K]`` the slots the rule may take: of ``slots`` (observed, or legal),
        those no heard neighbour takes and, with ``reach`` and ``relayed`` (``[..., K]``
        bool, None without relay), not relayed from beyond reach."""
        ok = slots & ~intent_lost(claims, self.yield_claimed)
        if self.reach is not None and relayed is not None:
            far = relayed_beyond(relayed, edges, self.reach, kin) if self.reach else relayed
            ok = ok & ~far
        return ok

    def pick(
        self, allowed: Tensor, slack: Tensor, eta: Tensor, prefer: Tensor | None = None
    ) -> Tensor:
        """``[...]`` the rule's action on the :meth:`estimates`: 1 + the slot taken, 0 =
        idle (:func:`least_slack_slot` with :func:`slot_cost`)."""
        cost = slot_cost(slack, eta, self.flight_weight)
        return least_slack_slot(allowed, slack, prefer, cost)

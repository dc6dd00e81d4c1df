"""GD (paper section 4.2): each free agent takes the nearest task it observes."""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from stagrl.config import ScenarioConfig
from stagrl.env import KEEP, RELEASE
from stagrl.env.rules import (
    Kinematics,
    SlackRule,
    intent_lost,
    least_slack_slot,
    servable,
    slot_cost,
)
from stagrl.policies.base import Policy
from stagrl.utils import is_num


class GreedyPolicy(Policy):
    """Nearest observed task, no coordination (conflicts allowed and counted in ACR).

    Observed tasks are ordered nearest first, so the nearest is slot 1 when any is seen;
    committed agents' actions are ignored by the env.
    """

    name = "greedy"
    paper_label = "GD"
    mode = "local"
    description = "GD: nearest observed task, no coordination"
    # nearest first needs no flight time; with types it keeps to its own type's tasks
    supports = frozenset({"speed_classes", "task_types", "radio_loss", "radio_latency"})

    def allowed(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[E, N, K]`` the slots this rule may take: every observed one (of its own type,
        with capability types)."""
        return servable(obs)

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        ok = self.allowed(obs)  # [E, N, K]
        if ok.shape[-1] == 0:
            return torch.zeros(ok.shape[:2], dtype=torch.long)
        # nearest first: the first allowed slot (max returns the first of equal maxima)
        first = ok.bool().view(torch.uint8).max(-1)
        return torch.where(first.values.bool(), first.indices + 1, 0)  # [E, N]; 0 = idle


class GreedyIntentPolicy(GreedyPolicy):
    """Greedy that listens to its neighbours (ours): the nearest observed task that no
    heard neighbour nearer to it is flying to and no heard free neighbour is nearer to
    (``obs["claims"]``, docs/scenario.md); idle when every observed task is so taken.
    A one-round "nearest agent wins" auction: conflicts remain only between agents out of
    each other's range or deciding in the same step for tasks the rule does not separate.

    The same information the STGGA actor gets, used by a fixed rule: the decentralised
    heuristic a learner with neighbour intent has to beat."""

    name = "greedy-intent"
    paper_label = None
    mode = "local"
    description = "GD + neighbour intent: nearest task no nearer neighbour takes"
    yield_claimed = False  # True: leave every task a heard agent flies to (env/rules.py)
    supports = GreedyPolicy.supports  # claims carry the radio's drops and the types

    def allowed(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Observed slots (of its own type) no nearer neighbour takes."""
        mask = servable(obs)  # [E, N, K]
        if mask.shape[-1] == 0:
            return mask
        return mask & ~intent_lost(obs["claims"], self.yield_claimed)  # claims [E, N, K, 3]


class GreedyETAPolicy(GreedyIntentPolicy):
    """``greedy-intent`` that also defers to heard agents still in service (ours): the
    nearest observed task that no nearer neighbour takes and that no heard agent in
    service will reach sooner as its next task (``obs["service_intent"]``,
    docs/scenario.md, *Neighbour intent*); idle when every observed task is so taken.

    The decentralised counterpart of ``hungarian-eta``, from what an agent can hear. The
    observation key exists only with ``ScenarioConfig(service_intent=True)``;
    :meth:`env_config` turns it on, so ``run_episodes`` builds its env with it."""

    name = "greedy-eta"
    mode = "local"
    description = "greedy-intent + heard agents in service that will get there sooner"

    def env_config(self, config: ScenarioConfig) -> ScenarioConfig:
        return config if config.service_intent else config.replace(service_intent=True)

    def allowed(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Slots greedy-intent allows that no heard agent in service takes sooner."""
        if "service_intent" not in obs:
            raise ValueError(
                "greedy-eta reads obs['service_intent']: build the env with "
                "ScenarioConfig(service_intent=True) (policy.env_config(config) does)"
            )
        ok = super().allowed(obs)  # [E, N, K]
        if ok.shape[-1] == 0:
            return ok
        return ok & ~(obs["service_intent"][..., 0] > 0)  # [E, N, K]


class LeastSlackPolicy(Policy):
    """Least slack first (ours): of the observed tasks that ``greedy-intent`` allows and
    that the agent can still reach before their deadline, the one with the least slack
    (``tau_rem`` minus the flight time); idle when none is reachable. Urgent tasks are
    served while they can be, nearer ones wait: an earliest-deadline rule on the same
    local observation and neighbour intent the learned actors get (no service intent).

    The family's members differ only in their :class:`~stagrl.env.rules.SlackRule`
    (``rule``, the one the actor's least-slack prior follows too); options that a member
    takes (``reach``, ``flight_weight``) replace its fields."""

    name = "least-slack"
    mode = "local"
    supports = GreedyPolicy.supports  # own flight times, types, the claims
    description = "greedy-intent's tasks, least slack first among the reachable"
    experimental = True  # a step towards least-cost-reach, which the tables list
    rule = SlackRule()  # this member's rule; an instance's is ``slack_rule``

    def __init__(self, config: ScenarioConfig, **options: float) -> None:
        super().__init__(config)
        if "reach" in options:
            reach = options["reach"]
            if not isinstance(reach, int | float) or isinstance(reach, bool) or not reach >= 0:
                raise ValueError(f"{self.name}: reach must be metres >= 0, got {reach!r}")
            options["reach"] = float(reach)
        if "flight_weight" in options:
            w = options["flight_weight"]
            if not (is_num(w) and 0 <= w < 1e3):
                raise ValueError(f"{self.name}: flight_weight must be in [0, 1000), got {w!r}")
            options["flight_weight"] = float(w)
        self.slack_rule = replace(self.rule, **options)

    @property
    def reach(self) -> float | None:
        return self.slack_rule.reach

    @property
    def flight_weight(self) -> float:
        return self.slack_rule.flight_weight

    def env_config(self, config: ScenarioConfig) -> ScenarioConfig:
        """With a ``reach``, one hop of relay (with the relayers' claims) where the scenario
        has none: that adds slots to the observation and changes nothing else."""
        if self.slack_rule.reach is None or config.relay_hops:
            return config
        return config.replace(relay_hops=1, relay_claims=True)

    def estimates(
        self, obs: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``[E, N, K]`` per slot: the flight time (s), the slack (s) and, with ``finish``,
        whether the service can end before the horizon (else None)."""
        time_left = obs["time_left"] if self.slack_rule.finish else None
        kin = Kinematics.of(self.cfg, obs)  # each agent's own speed class, when any
        return self.slack_rule.estimates(obs["tasks"], obs["edges"], kin, time_left)

    def allowed(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[E, N, K]`` the observed slots (of its own type, with capability types) the
        rule may take."""
        kin = Kinematics.of(self.cfg, obs)
        mask, relayed = servable(obs), obs.get("relayed")
        return self.slack_rule.allowed(mask, obs["claims"], relayed, obs["edges"], kin)

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        eta, slack, prefer = self.estimates(obs)
        return self.slack_rule.pick(self.allowed(obs), slack, eta, prefer)  # [E, N]; 0 = idle


class LeastSlackYieldPolicy(LeastSlackPolicy):
    """``least-slack`` that never takes a task a heard neighbour is flying to, even when it
    is nearer (ours). A committed agent keeps its task until it is served (eq. 3), so such
    a take always leaves two agents flying to one task: first come, first served instead of
    nearest wins."""

    name = "least-slack-yield"
    mode = "local"
    supports = GreedyPolicy.supports  # own flight times, types, the claims
    description = "least-slack that leaves every task a heard neighbour is flying to"
    experimental = True  # a step towards least-cost-reach (and stagrl-relay's teacher)
    rule = SlackRule(yield_claimed=True)


class LeastSlackFinishPolicy(LeastSlackPolicy):
    """``least-slack-yield`` that, of the tasks it may take, prefers those whose service it
    can finish before the horizon (``obs["time_left"]``, ours); the least-slack one of
    those, else of all. Only the last minutes differ: a task still in service at the
    horizon is neither completed nor expired, so starting it there serves no metric but
    blocks the agent."""

    name = "least-slack-finish"
    mode = "local"
    supports = GreedyPolicy.supports  # own flight times, types, the claims
    description = "least-slack-yield that prefers tasks it can finish before the horizon"
    experimental = True  # a step towards least-cost-reach
    rule = SlackRule(yield_claimed=True, finish=True)


class LeastSlackReachPolicy(LeastSlackPolicy):
    """``least-slack-finish`` that also takes relayed tasks (``obs["relayed"]``,
    ScenarioConfig.relay_hops) within ``reach`` metres of the agent (ours). The agent's own
    slots lie within R_obs; relayed ones reach as far as a heard neighbour's R_obs, and
    least slack first on all of them sends agents on long flights to urgent tasks. Without
    relay it would be ``least-slack-finish`` exactly, so :meth:`env_config` turns on one
    hop of relay (with the relayers' claims) where the scenario has none: that adds slots
    to the observation and changes nothing else.

    Option ``reach`` (m, default 600 = 1.5 R_obs of the paper's scenario; 0 = own slots
    only)."""

    name = "least-slack-reach"
    mode = "local"
    supports = GreedyPolicy.supports  # own flight times, types, the claims
    description = "least-slack-finish that also takes relayed tasks within reach (600 m)"
    experimental = True  # a step towards least-cost-reach
    rule = SlackRule(yield_claimed=True, finish=True, reach=600.0)

    def __init__(self, config: ScenarioConfig, reach: float = 600.0) -> None:
        super().__init__(config, reach=reach)


class LeastCostReachPolicy(LeastSlackPolicy):
    """``least-slack-reach`` that ranks the reachable tasks by their slack plus
    ``flight_weight`` times the flight time (ours; :func:`~stagrl.env.rules.slot_cost`)
    instead of the slack alone: of two tasks, the farther is taken first only when it is
    more urgent by more than ``flight_weight`` times the extra flight. Least slack first
    saves urgent tasks and sends agents on long flights for them; nearest first serves
    more tasks and lets urgent ones expire; this trades the two.

    Options ``reach`` (as ``least-slack-reach``) and ``flight_weight`` (default 2, chosen on
    500 validation episodes, seeds 2,000,000…, at N = 30, λ = 0.6: docs/results.md; 0 is
    ``least-slack-reach``)."""

    name = "least-cost-reach"
    mode = "local"
    supports = GreedyPolicy.supports  # own flight times, types, the claims
    description = "least-slack-reach ranked by slack + 2 x flight time"
    rule = SlackRule(yield_claimed=True, finish=True, reach=600.0, flight_weight=2.0)

    def __init__(
        self, config: ScenarioConfig, reach: float = 600.0, flight_weight: float = 2.0
    ) -> None:
        super().__init__(config, reach=reach, flight_weight=flight_weight)


class LeastCostReachRetargetPolicy(LeastCostReachPolicy):
    """``least-cost-reach`` whose travelling agents may change their minds (ours; relaxes
    eq. 3). Each step every agent not in service applies the rule to its own observation.
    Its current target stays a candidate (reachable and preferred, whatever the slack and
    finish estimates say) unless a heard agent nearer to it flies there too, and is ranked
    ``margin`` seconds cheaper than :func:`~stagrl.env.rules.slot_cost` makes it.

    A free agent acts as in ``least-cost-reach``. A travelling agent whose target is among
    its slots switches to the rule's pick when that is another task; it keeps its task when
    the pick is its task or none; it is released when its task is lost to a nearer agent
    and it has nothing else to take. Each agent still decides alone, from what it observes
    and hears; only the switch needs ``SwarmEnv.step_global``, eq. 3's env entry having no
    way to re-target.

    Option ``margin`` (s, default 0): how much cheaper another task must be to switch to;
    a margin beyond any cost (e.g. 1000) leaves only the release of lost tasks. A reference,
    not a table row: what re-targeting is worth to a decentralised rule, beside
    ``hungarian-dl`` and ``hungarian-dl-commit`` (docs/results.md)."""

    name = "least-cost-reach-retarget"
    mode = "global"
    supports = GreedyPolicy.supports  # own flight times, types, the claims
    description = "least-cost-reach whose travelling agents switch to the rule's pick"
    experimental = True  # a probe: what re-targeting is worth to a decentralised rule

    def __init__(
        self,
        config: ScenarioConfig,
        reach: float = 600.0,
        flight_weight: float = 2.0,
        margin: float = 0.0,
    ) -> None:
        super().__init__(config, reach, flight_weight)
        if not (is_num(margin) and margin >= 0 and math.isfinite(margin)):
            raise ValueError(
                f"least-cost-reach-retarget: margin must be seconds >= 0, got {margin!r}"
            )
        self.margin = float(margin)

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        ids = obs["task_id"]  # [E, N, K] global task id of each slot (-1: padding)
        free, target = obs["free"], obs["target"]  # [E, N]
        if ids.shape[-1] == 0:
            return torch.where(free, RELEASE, KEEP)
        own = (ids == target.unsqueeze(-1)) & (target >= 0).unsqueeze(-1)  # [E, N, K]
        claims = obs["claims"]  # [E, N, K, 3]: a heard claimant nearer to the own target
        lost = own & (claims[..., 0] > 0) & (claims[..., 1] > 0)  # wins it: leave it
        keep = own & ~lost
        eta, slack, prefer = self.estimates(obs)  # finish is on: prefer is a tensor
        # its own task stays a candidate whatever the estimates say (it is on its way)
        slack = torch.where(keep, slack.clamp_min(0.0), slack)
        prefer = prefer | keep
        cost = slot_cost(slack, eta, self.flight_weight)
        cost = (slack if cost is None else cost) - self.margin * keep
        pick = least_slack_slot(self.allowed(obs) | keep, slack, prefer, cost)  # [E, N]
        picked = ids.gather(-1, (pick - 1).clamp_min(0).unsqueeze(-1)).squeeze(-1)  # [E, N]
        # the picked task's column of obs["global_tasks"]
        gid = obs["global_task_id"]  # [E, W]
        column = (gid.unsqueeze(1) == picked.unsqueeze(-1)).to(torch.uint8).argmax(-1)
        switch = ~free & own.any(-1) & (pick > 0) & (picked != target)
        out = torch.where(free, torch.where(pick > 0, column, RELEASE), KEEP)
        out = torch.where(switch, column, out)
        out = torch.where(lost.any(-1) & (pick == 0), RELEASE, out)  # nothing else to take
        return torch.where(obs["in_service"], KEEP, out)  # [E, N]

"""The training recipes (:data:`RECIPES`, :func:`recipe`: scenario, PPO, actor and critic
settings by name; the shipped ones are also files in configs/) and the ablations of
Table 4 (:data:`ABLATIONS`, :func:`apply_ablation`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from stagrl.algorithms import get_algorithm

# ablation name -> (which config, field changes); the paper's Table 4 rows, then ours
ABLATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "no-gate": ("actor", {"gate": False}),
    "standard-gcn": ("critic", {"beta": 0.0}),
    "no-edges": ("actor", {"edge_features": False}),
    "zero-padding": ("actor", {"masking": False}),
    "no-intent": ("actor", {"intent": False}),  # the paper's observation (no obs["claims"])
}


@dataclass(frozen=True)
class Recipe:
    """Field changes a training recipe makes to each config (before the user's own)."""

    description: str
    scenario: dict[str, Any]
    ppo: dict[str, Any]
    actor: dict[str, Any]
    critic: dict[str, Any]


# our recipes: the decision engine, E = 16, imitation of least-slack first; the critic that
# sees each agent's choice and the time to go
_IMITATE = {"engine": "decision", "num_envs": 16, "bc_teacher": "least-slack"}
_SEES_CHOICE = {"choice": True, "time_to_go": True}
# ours: the team reward, 2 imitation iterations then PPO at 3e-3, the residual prior; and
# the same on relayed information
_TEAM = {"reward": "team", "w_exp": 3.0}
_OURS_PPO = {**_IMITATE, "bc_iterations": 2, "lr": 3e-3}
_OURS_ACTOR = {"intent": True, "slack": True, "prior": 2.0}
_RELAY_SCENARIO = {**_TEAM, "relay_hops": 1}
_RELAY_ACTOR = {**_OURS_ACTOR, "relay": True}
_YIELD_TEACHER = {**_OURS_PPO, "bc_teacher": "least-slack-yield"}
# the fcfs family: relayed intent, claimed slots are not actions; then the clock
_FCFS_SCENARIO = {**_RELAY_SCENARIO, "relay_claims": True}
_FINISH_ACTOR = {**_RELAY_ACTOR, "yield_claimed": True, "finish": True}
_COST_ACTOR = {**_FINISH_ACTOR, "prior_reach": 600.0, "prior_flight_weight": 2.0}
_COOP_SCENARIO = {**_FCFS_SCENARIO, "reward": "coop"}


def _teacher(name: str) -> dict[str, Any]:
    """The fcfs family's PPO settings with imitation teacher ``name``."""
    return {**_YIELD_TEACHER, "bc_teacher": name}


def _on_cost(doc: str, scenario: dict[str, Any], **actor: Any) -> Recipe:
    """A recipe whose prior and imitation teacher are least-cost-reach (``_COST_ACTOR``
    plus ``actor``), with the fcfs family's PPO settings and the choice-aware critic."""
    return Recipe(
        doc,
        scenario=scenario,
        ppo=_teacher("least-cost-reach"),
        actor={**_COST_ACTOR, **actor},
        critic=_SEES_CHOICE,
    )


# the STA-GRL rows of the tables (docs/training-notes.md, *Recipes*)
RECIPES: dict[str, Recipe] = {
    "paper": Recipe(
        "the paper's observation (no neighbour intent), reward (eq. 7-10), critic and "
        "per-step GAE (eq. 26-27)",
        scenario={"reward": "paper"},
        ppo={"engine": "step", "num_envs": 16},
        actor={"intent": False},
        critic={"choice": False, "time_to_go": False},
    ),
    "imitation": Recipe(
        "neighbour intent, the tcr reward with an expiry as costly as a start, a critic that "
        "sees each agent's choice and the time to go, per-decision GAE, and 6 iterations "
        "imitating least-slack before PPO (the first recipe of ours)",
        scenario={"reward": "tcr", "w_exp": 1.0},
        ppo={**_IMITATE, "bc_iterations": 6},
        actor={"intent": True},
        critic=_SEES_CHOICE,
    ),
    "ours": Recipe(
        "neighbour intent and slack inputs, a residual policy over least-slack (prior 2), "
        "the team reward with an expiry priced at 3 starts, a critic that sees each "
        "agent's choice and the time to go, per-decision GAE, 2 iterations imitating "
        "least-slack, then PPO at lr 3e-3",
        scenario=_TEAM,
        ppo=_OURS_PPO,
        actor=_OURS_ACTOR,
        critic=_SEES_CHOICE,
    ),
    "ours-relay": Recipe(
        "ours, with the tasks that heard agents observe relayed over one hop into each "
        "agent's star graph (ScenarioConfig.relay_hops = 1; the prior stays least-slack on "
        "the agent's own slots)",
        scenario=_RELAY_SCENARIO,
        ppo=_OURS_PPO,
        actor=_RELAY_ACTOR,
        critic=_SEES_CHOICE,
    ),
    "ours-relay-yield": Recipe(
        "ours-relay, with the prior and the imitation teacher following least-slack-yield "
        "(no task a heard agent is flying to is taken, nearer or not)",
        scenario=_RELAY_SCENARIO,
        ppo=_YIELD_TEACHER,
        actor={**_RELAY_ACTOR, "prior_yield": True},
        critic=_SEES_CHOICE,
    ),
    "ours-relay-fcfs": Recipe(
        "ours-relay, first come first served: a slot a heard agent is flying to is not an "
        "action (ActorConfig.yield_claimed), relayed slots' claims count the agents the "
        "relayers hear (ScenarioConfig.relay_claims); the imitation teacher is "
        "least-slack-yield",
        scenario=_FCFS_SCENARIO,
        ppo=_YIELD_TEACHER,
        actor={**_RELAY_ACTOR, "yield_claimed": True},
        critic=_SEES_CHOICE,
    ),
    "ours-relay-finish": Recipe(
        "ours-relay-fcfs with the clock: the actor sees which slots it can finish before "
        "the horizon (ActorConfig.finish), and the prior and the imitation teacher follow "
        "least-slack-finish",
        scenario=_FCFS_SCENARIO,
        ppo=_teacher("least-slack-finish"),
        actor=_FINISH_ACTOR,
        critic=_SEES_CHOICE,
    ),
    "ours-relay-done": Recipe(
        "ours-relay-finish with the team reward paid at service completion instead of the "
        "start (ScenarioConfig.reward = 'team-done'): a service still running at the "
        "horizon pays nothing, as it counts in neither TCR nor completed/arrived",
        scenario={**_FCFS_SCENARIO, "reward": "team-done"},
        ppo=_teacher("least-slack-finish"),
        actor=_FINISH_ACTOR,
        critic=_SEES_CHOICE,
    ),
    "ours-relay-reach": Recipe(
        "ours-relay-finish with the prior and the imitation teacher also taking the "
        "relayed tasks within 600 m (least-slack-reach; ActorConfig.prior_reach)",
        scenario=_FCFS_SCENARIO,
        ppo=_teacher("least-slack-reach"),
        actor={**_FINISH_ACTOR, "prior_reach": 600.0},
        critic=_SEES_CHOICE,
    ),
    "ours-relay-cost": _on_cost(
        "ours-relay-reach with the prior and the imitation teacher ranking the reachable "
        "slots by slack + 2 x flight time (least-cost-reach; ActorConfig.prior_flight_weight)",
        _FCFS_SCENARIO,
    ),
    "ours-relay-coop": _on_cost(
        "ours-relay-cost with the distance term shared too (ScenarioConfig.reward = "
        "'coop'): every agent's reward is the team's / N, so a flight costs its agent what "
        "it costs the team",
        _COOP_SCENARIO,
    ),
    "ours-relay-commit": _on_cost(
        "ours-relay-coop where the rule takes a slot, idle is not an action "
        "(ActorConfig.commit): the network chooses which task, not whether to work",
        _COOP_SCENARIO,
        commit=True,
    ),
    "ours-relay-commit-done": _on_cost(
        "ours-relay-commit paid at service completion (ScenarioConfig.reward = "
        "'coop-done'): a start that cannot finish before the horizon pays nothing",
        {**_FCFS_SCENARIO, "reward": "coop-done"},
        commit=True,
    ),
    "ours-relay-complete": _on_cost(
        "ours-relay-commit-done with no expiry penalty (w_exp = 0): the team's return is "
        "completed - w_dist x flown, so it ranks policies by completed/arrived, which "
        "deferring work cannot raise",
        {**_FCFS_SCENARIO, "reward": "coop-done", "w_exp": 0.0},
        commit=True,
    ),
}


def recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; known: {', '.join(RECIPES)}")
    return RECIPES[name]


def apply_ablation(
    algo: str, name: str | None, actor_config: Any = None, critic_config: Any = None
) -> tuple[Any, Any]:
    """Actor and critic configs of ablation ``name`` (None = the full model) on top of the
    given configs (defaults when None)."""
    spec = get_algorithm(algo)
    actor_config = actor_config if actor_config is not None else spec.actor_config()
    critic_config = critic_config if critic_config is not None else spec.critic_config()
    if name is None:
        return actor_config, critic_config
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; known: {', '.join(ABLATIONS)}")
    which, changes = ABLATIONS[name]
    base = actor_config if which == "actor" else critic_config
    missing = [k for k in changes if k not in base.to_dict()]
    if missing:
        known = {"actor": actor_config.to_dict(), "critic": critic_config.to_dict()}
        fits = [n for n, (w, c) in ABLATIONS.items() if all(k in known[w] for k in c)]
        raise ValueError(
            f"--ablation {name} does not apply to {algo} (its {which} has no {missing[0]}); "
            f"ablations of {algo}: {', '.join(fits) or 'none'}"
        )
    if which == "actor":
        return type(actor_config).from_dict({**actor_config.to_dict(), **changes}), critic_config
    return actor_config, type(critic_config).from_dict({**critic_config.to_dict(), **changes})

"""Train an allocator with PPO (paper section 3.5) on batched ``SwarmEnv`` rollouts.

One iteration: collect E whole episodes side by side (E = ``PPOConfig.num_envs``; episode
seeds ``seed * 10_000 + i * E + e`` for the i-th iteration, taken modulo ``EVAL_SEED`` so
they stay below it), GAE, PPO epochs, then what :func:`stagrl.experiments.run_loop.run`
does for every trainer (evaluation, log row, checkpoints, resume). With the default
``engine="decision"`` only decision points are stored and replayed and GAE runs per decision
(semi-MDP, docs/training-notes.md); ``engine="step"`` keeps every agent-step, per-step GAE
(eq. 26-27 as written) and chunked recurrent replay. Which models an algorithm trains is
looked up in ``stagrl.algorithms.ALGORITHMS``; the PPO code is the same for all.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Any

import torch

from stagrl.algorithms import get_algorithm
from stagrl.algorithms.bc import bc_update
from stagrl.algorithms.buffers import Rollout, RolloutBuffer
from stagrl.algorithms.decisions import DecisionBuffer, DecisionRollout, decision_mask
from stagrl.algorithms.ppo import (
    PPOConfig,
    ValueNormalizer,
    decision_update,
    log_prob_entropy,
    ppo_update,
    prepare,
    prepare_decisions,
)
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.evaluate import EVAL_SEED
from stagrl.experiments.run_loop import (
    CHECKPOINT,
    COLUMNS,
    PROGRESS,
    RunConfig,
    checkpoint_payload,
    evaluate_actor,
    pop_counters,
    rng_state,
    run,
    save_checkpoint,
    set_rng,
    train_seeds,
)
from stagrl.limits import rollout_bytes
from stagrl.models.stgga_packed import PackedSTGGA, packs
from stagrl.policies.base import OwnSlotsPolicy, Policy

__all__ = [
    "ABLATIONS",
    "CHECKPOINT",
    "RECIPES",
    "COLUMNS",
    "PROGRESS",
    "Learner",
    "PPOTrainer",
    "Recipe",
    "apply_ablation",
    "checkpoint_payload",
    "collect",
    "collect_decisions",
    "evaluate_actor",
    "recipe",
    "save_checkpoint",
    "train",
    "train_seeds",
]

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


# ---------------------------------------------------------------------- the trainer
def train(
    algo: str = "stagrl",
    scenario: ScenarioConfig | None = None,
    ppo_config: PPOConfig | None = None,
    actor_config: Any = None,
    critic_config: Any = None,
    out_dir: str | os.PathLike[str] = "runs/stagrl",
    minutes: float | None = None,
    iterations: int | None = None,
    seed: int = 0,
    resume: bool = False,
    progress: bool | str = True,
    *,
    eval_every: int = 10,
    eval_episodes: int = 16,
    eval_seed: int = EVAL_SEED,
    keep_best: bool = False,
    select_on: str = "tcr",
    eval_cells: tuple[tuple[int, float], ...] | None = None,
    checkpoint_every_s: float = 300.0,
    agents_range: tuple[int, int] | None = None,
    rate_range: tuple[float, float] | None = None,
    allow_empty_replay: bool = False,
    loggers: tuple[str, ...] | None = None,
) -> dict[str, Any]:
    """Train ``algo`` with its registered trainer (PPO; MADDPG for ``"maddpg"``, whose
    config then goes in ``ppo_config``) until ``iterations`` iterations or ``minutes`` of
    training in all (both None: until interrupted); the run settings are those of
    :class:`~stagrl.experiments.run_loop.RunConfig`. Returns ``{"iteration", "env_steps",
    "wall_s", "checkpoint", "last": last CSV row}``. ``eval_every=0`` turns evaluation off.
    ``agents_range`` / ``rate_range`` train a generalist: each iteration's N / lambda are
    drawn from them (evaluation stays on ``scenario``, or on the ``eval_cells``).
    ``allow_empty_replay`` (MADDPG): resume even when ``replay.pt`` is missing or belongs to
    another iteration, with an empty replay buffer. ``loggers``: where metrics go beside
    ``progress.csv`` (:data:`~stagrl.experiments.run_log.LOGGERS`; default TensorBoard when
    installed)."""
    from stagrl.experiments.trainers import trainer_for  # the registry imports this module

    rc = RunConfig(
        minutes=minutes, iterations=iterations, seed=seed, resume=resume, progress=progress,
        eval_every=eval_every, eval_episodes=eval_episodes, eval_seed=eval_seed,
        keep_best=keep_best, select_on=select_on, eval_cells=eval_cells,
        checkpoint_every_s=checkpoint_every_s,
        agents_range=agents_range, rate_range=rate_range, loggers=loggers,
    )  # fmt: skip
    cls = trainer_for(algo)
    if allow_empty_replay and cls.trainer != "maddpg":
        raise ValueError(f"--allow-empty-replay applies to maddpg, not {algo}")
    plugin = cls(allow_empty_replay) if cls.trainer == "maddpg" else cls()
    return run(plugin, algo, scenario, ppo_config, actor_config, critic_config, out_dir, rc)


def make_ppo_learner(spec, scenario, cfg, actor_config, critic_config, seed: int) -> Learner:
    """The actor and critic of ``spec`` with their Adam optimisers (one per network: eq. 29
    and 30 are minimised apart), the value normaliser and the sampling generator."""
    actor = spec.make_actor(actor_config, scenario)
    critic = spec.make_critic(critic_config, scenario)
    return Learner(
        actor,
        critic,
        torch.optim.Adam(actor.parameters(), lr=cfg.lr, eps=cfg.adam_eps),
        torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr, eps=cfg.adam_eps),
        ValueNormalizer(cfg.value_norm),
        torch.Generator().manual_seed(seed),
    )


class PPOTrainer:
    """PPO's collect and update for :func:`~stagrl.experiments.run_loop.run`."""

    trainer = "ppo"
    config = ("PPO config", "ppo", PPOConfig)

    def make_learner(self, spec, scenario, cfg, actor_config, critic_config, seed, out, saved):
        learner = make_ppo_learner(spec, scenario, cfg, actor_config, critic_config, seed)
        self.cfg = cfg
        self.imitating = False
        self.env_steps = 0
        if cfg.bc_teacher:
            self.teacher(scenario)  # a bad teacher name fails before any work
        if saved is not None:
            learner.load_state_dict(saved)
        return learner

    def teacher(self, scenario: ScenarioConfig) -> Policy:
        return imitation_teacher(self.cfg.bc_teacher, self.cfg.bc_relayed, scenario)

    def collect(self, env, learner, seeds, env_steps):
        pop_counters(learner.actor)  # actor-side counters (zero-padding drops): this rollout's
        self.env_steps = env_steps  # before this iteration: the learning-rate schedule's clock
        teacher_envs = dagger_teacher_envs(env, env_steps, self.cfg.bc_iterations)
        self.imitating = teacher_envs is not None
        if self.imitating:
            rollout, episode = collect_decisions(
                env, learner, seeds, self.teacher(env.cfg), teacher_envs
            )
            extras = pop_counters(learner.actor)
            return rollout, episode, {**extras, "bc/teacher_fraction": teacher_envs / env.num_envs}
        if self.cfg.engine == "decision":
            rollout, episode = collect_decisions(env, learner, seeds)
        else:
            rollout, episode = collect(env, learner, self.cfg.chunk_length, seeds)
        return rollout, episode, pop_counters(learner.actor)

    def update(self, rollout, learner):
        # GAE (eq. 26-27; per decision or per step), value and advantage normalisation,
        # then PPO epochs (eq. 25-30)
        cfg = self.cfg
        rates = self.learning_rates(self.env_steps)
        for optim, rate in zip((learner.actor_optim, learner.critic_optim), rates, strict=True):
            for group in optim.param_groups:
                group["lr"] = rate
        if self.imitating:  # behaviour cloning, the critic fits the behaviour's returns
            diag = prepare_decisions(rollout, learner.value_norm, cfg)
            return {**bc_update(rollout, *learner.parts(), cfg), **diag}
        if cfg.engine == "decision":
            diag = prepare_decisions(rollout, learner.value_norm, cfg)
            return {**decision_update(rollout, *learner.parts(), cfg), **diag}
        diag = prepare(rollout, learner.value_norm, cfg)
        return {**ppo_update(rollout, *learner.parts(), cfg), **diag}

    def learning_rates(self, env_steps: int) -> tuple[float, float]:
        """(actor, critic) learning rates of the update after ``env_steps`` env-steps:
        constant, or falling linearly to 0 at ``lr_anneal_steps``."""
        cfg = self.cfg
        frac = max(0.0, 1.0 - env_steps / cfg.lr_anneal_steps) if cfg.lr_anneal_steps else 1.0
        return cfg.lr * frac, cfg.critic_lr * frac

    def after_eval(self, learner) -> None:
        pop_counters(learner.actor)  # evaluation's counters are not the rollout's

    def after_save(self, snapshot, out, complete) -> None:
        pass

    def memory(self, scenario, cfg, actor_config, critic_config) -> dict[str, int]:
        return {"--num-envs": rollout_bytes(cfg.num_envs, scenario)}


# ---------------------------------------------------------------------- collect / evaluate
def collect(
    env: SwarmEnv, learner: Learner, chunk: int, seeds: list[int]
) -> tuple[Rollout, dict[str, torch.Tensor]]:
    """Roll out one batch of episodes with actions sampled from the actor. Returns the
    :class:`Rollout` and ``info["episode"]`` (per-env metrics)."""
    actor, critic, value_norm = learner.actor, learner.critic, learner.value_norm
    obs = env.reset(seeds=seeds)
    e, n = obs["agent"].shape[:2]
    state = actor.initial_state(e, n)
    reset = torch.ones(e, dtype=torch.bool)  # [E]
    buffer = RolloutBuffer(chunk)
    info: dict[str, Any] = {}
    actor.eval()
    critic.eval()
    with torch.no_grad():
        for _ in range(env.cfg.horizon):
            logits, next_state, _ = actor(obs, state, reset)  # [E, N, K+1]
            values = value_norm.denormalize(critic(obs))  # [E, N]
            probs = torch.softmax(logits, -1).reshape(e * n, -1)
            actions = torch.multinomial(probs, 1, generator=learner.generator).reshape(
                e, n
            )  # [E, N]
            logp, _ = log_prob_entropy(logits, actions)
            next_obs, reward, done, info = env.step(actions)
            buffer.add(obs, state, actions, logp, values, reward, done, reset)
            obs, state, reset = next_obs, next_state, done
            if bool(done.all()):
                break
        last_values = value_norm.denormalize(critic(obs))  # [E, N]; unused after done
    if "episode" not in info:
        raise RuntimeError("the rollout ended before the episodes did (no info['episode'])")
    return buffer.finish(last_values), info["episode"]


def imitation_teacher(name: str, relayed: bool, scenario: ScenarioConfig) -> Policy:
    """The imitation phase's teacher ``name``: a local allocator that reads only the
    observation the env already builds (its labels are actions of eq. 3); with ``relayed``
    False the relayed slots are hidden from it."""
    from stagrl.policies import make_policy

    teacher = make_policy(name, scenario)
    if teacher.mode != "local" or teacher.learned:
        raise ValueError(
            f"bc_teacher {name!r} must be a local, fixed allocator (e.g. least-slack, "
            "greedy-intent)"
        )
    if teacher.env_config(scenario) != scenario:
        raise ValueError(
            f"bc_teacher {name!r} reads an observation option the training scenario lacks; "
            "turn it on with --set (see its description)"
        )
    return teacher if relayed else OwnSlotsPolicy(teacher)


def dagger_teacher_envs(env: SwarmEnv, env_steps: int, bc_iterations: int) -> int | None:
    """How many of the envs the teacher acts in at the iteration after ``env_steps``
    (DAgger mixing: a share falling from 1 to 0 over the ``bc_iterations`` imitation
    iterations); None once imitation is over."""
    it = env_steps // (env.cfg.horizon * env.num_envs)
    if it >= bc_iterations:
        return None
    return round((1.0 - it / bc_iterations) * env.num_envs)


def collect_decisions(
    env: SwarmEnv,
    learner: Learner,
    seeds: list[int],
    teacher: Policy | None = None,
    teacher_envs: int = 0,
) -> tuple[DecisionRollout, dict[str, torch.Tensor]]:
    """Roll out one batch of episodes (actions sampled from the actor, the same draws as
    :func:`collect`) keeping only the decision points; the critic runs only on the graphs
    where some agent decides, once after the last step. Returns the :class:`DecisionRollout`
    and ``info["episode"]``.

    With a ``teacher`` (imitation, :mod:`~stagrl.algorithms.bc`) the stored actions are the
    teacher's labels, and the teacher acts in the first ``teacher_envs`` envs (DAgger
    mixing: the actor acts in the others)."""
    actor, critic, value_norm = learner.actor, learner.critic, learner.value_norm
    obs = env.reset(seeds=seeds)
    e, n = obs["agent"].shape[:2]
    # the packed inference step where it applies (the same decisions, models/stgga_packed.py);
    # each decision's state is stored in the reference's layout, which the update replays
    packed = PackedSTGGA(actor) if packs(actor) else None
    state = (packed or actor).initial_state(e, n)
    reset = torch.ones(e, dtype=torch.bool)  # [E]
    buffer = DecisionBuffer()
    info: dict[str, Any] = {}
    actor.eval()
    critic.eval()
    if teacher is not None:
        teacher.reset(e, seeds)
        by_teacher = (torch.arange(e) < teacher_envs).unsqueeze(1)  # [E, 1]
    with torch.inference_mode():
        for _ in range(env.cfg.horizon):
            if packed is not None:
                logits, next_state = packed.step(obs, state, reset)  # [E, N, K+1]
                # the state before reset, as the reference forward is given it
                stored = functools.partial(packed.reference_state, state)
            else:
                logits, next_state, _ = actor(obs, state, reset)  # [E, N, K+1]
                stored = state
            probs = torch.softmax(logits, -1).reshape(e * n, -1)
            actions = torch.multinomial(probs, 1, generator=learner.generator).reshape(e, n)
            logp, _ = log_prob_entropy(logits, actions)  # [E, N]
            decides = decision_mask(obs)  # [E, N]
            acted = actions
            if teacher is not None:  # label every decision; the teacher acts in some envs
                actions = teacher.act(obs)  # [E, N]
                acted = torch.where(by_teacher, actions, acted)
            buffer.add(obs, stored, reset, decides, actions, logp)
            next_obs, reward, done, info = env.step(acted)
            buffer.add_step(reward, done)
            obs, state, reset = next_obs, next_state, done
            if bool(done.all()):
                break
        if "episode" not in info:
            raise RuntimeError("the rollout ended before the episodes did (no info['episode'])")
        rollout = buffer.finish()
        # V(S_t) of the graphs with a decision, once at the end in size-sorted chunks
        with torch.no_grad():
            if hasattr(critic, "propagation"):  # the topology-aware critic: eq. 24 once
                rollout.cache_propagation(critic.propagation)
            rollout.evaluate_graphs(lambda graph_obs: value_norm.denormalize(critic(graph_obs)))
    return rollout, info["episode"]


@dataclass
class Learner:
    """What training changes: the networks, their optimisers, the value normaliser and the
    random generator (action sampling and minibatch shuffling)."""

    actor: torch.nn.Module
    critic: torch.nn.Module
    actor_optim: torch.optim.Optimizer
    critic_optim: torch.optim.Optimizer
    value_norm: ValueNormalizer
    generator: torch.Generator

    def parts(self) -> tuple[Any, ...]:
        """Positional arguments of :func:`~stagrl.algorithms.ppo.ppo_update` after the rollout."""
        return (
            self.actor,
            self.critic,
            self.actor_optim,
            self.critic_optim,
            self.value_norm,
            self.generator,
        )

    @property
    def nets(self) -> dict[str, torch.nn.Module]:
        return {"actor": self.actor, "critic": self.critic}

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "rng": rng_state(self.generator),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.value_norm.load_state_dict(state["value_norm"])
        set_rng(state["rng"], self.generator)

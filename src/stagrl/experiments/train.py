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
from dataclasses import dataclass
from typing import Any

import torch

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
from stagrl.experiments.imitation import dagger_teacher_envs, imitation_teacher
from stagrl.experiments.recipes import ABLATIONS, RECIPES, Recipe, apply_ablation, recipe
from stagrl.experiments.run_loop import (
    CHECKPOINT,
    COLUMNS,
    PROGRESS,
    checkpoint_payload,
    evaluate_actor,
    pop_counters,
    rng_state,
    save_checkpoint,
    set_rng,
    train_seeds,
)
from stagrl.experiments.trainers import train
from stagrl.limits import rollout_bytes
from stagrl.models.stgga_packed import PackedSTGGA, packs
from stagrl.policies.base import Policy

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


# ---------------------------------------------------------------------- the trainer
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

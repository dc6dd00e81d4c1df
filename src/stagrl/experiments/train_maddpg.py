"""Train the MADDPG baseline (paper section 4.2) with the STA-GRL run machinery.

Same run loop as PPO (:func:`stagrl.experiments.run_loop.run`: run folder, ``progress.csv``
columns, held-out evaluation, atomic checkpoints, resume, NaN and signal handling); only
the collect and the update differ. One iteration: collect E whole episodes side by side (the same
episode seeds as PPO's iteration i), every env step's E joint transitions into the replay
buffer, then ``updates_per_iteration`` MADDPG gradient steps (``stagrl.algorithms.maddpg``).
So ``iterations`` counts the same env steps as PPO: 64 iterations x 8 envs x 300 steps =
153,600 env steps.

Checkpoint: the ``stagrl-checkpoint`` format with ``maddpg`` (the MADDPGConfig) in place
of ``ppo`` and the target networks ``target_actor`` / ``target_critic`` beside the nets.
The replay buffer is too large for it (:func:`stagrl.limits.replay_bytes`: about 2.6 GB,
2.4 GiB, for N = 30 at the defaults: ``buffer_size`` x ~51 kB), so it goes to
``out_dir/replay.pt`` whenever the checkpoint is written to disk, the checkpoint first.
An interrupt (SIGINT, SIGTERM) or a NaN in mid-iteration takes that iteration's
transitions out of the buffer again (:meth:`ReplayBuffer.rollback`) before writing it, so
the pair always matches.
``resume`` reloads it and requires that it belongs to the checkpoint's iteration: only a
kill between the two writes can break that, and then resuming is an error unless
``allow_empty_replay`` (``--allow-empty-replay``) accepts an empty buffer, filled again
before updates resume.
"""

from __future__ import annotations

import copy
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from stagrl.algorithms.bc import bc_loss
from stagrl.algorithms.maddpg import (
    MADDPGConfig,
    ReplayBuffer,
    decision_mask,
    epsilon,
    explore,
    maddpg_step,
)
from stagrl.algorithms.ppo import Means, adam_step
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.imitation import dagger_teacher_envs, imitation_teacher
from stagrl.experiments.run_loop import rng_state, save_checkpoint, set_rng
from stagrl.experiments.trainers import train
from stagrl.limits import replay_bytes
from stagrl.models.mlp import global_input, local_dim, state_dim
from stagrl.policies.base import Policy

REPLAY = "replay.pt"


@dataclass
class MADDPGLearner:
    """What MADDPG training changes: the nets, their targets, optimisers and the random
    generator (exploration, minibatch sampling, Gumbel noise, decider draws)."""

    actor: torch.nn.Module
    critic: torch.nn.Module
    target_actor: torch.nn.Module
    target_critic: torch.nn.Module
    actor_optim: torch.optim.Optimizer
    critic_optim: torch.optim.Optimizer
    generator: torch.Generator

    @property
    def nets(self) -> dict[str, torch.nn.Module]:
        return {
            "actor": self.actor,
            "critic": self.critic,
            "target_actor": self.target_actor,
            "target_critic": self.target_critic,
        }

    @property
    def optims(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_optim, "critic": self.critic_optim}

    def state_dict(self) -> dict[str, Any]:
        return {
            **{k: v.state_dict() for k, v in self.nets.items()},
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "rng": rng_state(self.generator),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for key, net in self.nets.items():
            net.load_state_dict(state[key])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        set_rng(state["rng"], self.generator)


# ---------------------------------------------------------------------- the trainer
def train_maddpg(
    algo: str = "maddpg",
    scenario: ScenarioConfig | None = None,
    maddpg_config: MADDPGConfig | None = None,
    actor_config: Any = None,
    critic_config: Any = None,
    out_dir: str | os.PathLike[str] = "runs/maddpg",
    **run_options: Any,
) -> dict[str, Any]:
    """Train MADDPG until ``iterations`` iterations or ``minutes`` in all:
    :func:`stagrl.experiments.trainers.train` (the same run options and return value) with
    ``maddpg_config`` as the trainer config. ``allow_empty_replay=True``: on resume, a
    missing or mismatched ``replay.pt`` starts an empty buffer instead of being an error."""
    return train(algo, scenario, maddpg_config, actor_config, critic_config, out_dir, **run_options)


class MADDPGTrainer:
    """MADDPG's collect (exploration, every joint transition into the replay) and update
    (gradient steps on replayed minibatches) for :func:`~stagrl.experiments.run_loop.run`.
    The replay buffer is written beside the checkpoint (``replay.pt``) when it matches it."""

    trainer = "maddpg"
    config = ("MADDPG config", "maddpg", MADDPGConfig)

    def __init__(self, allow_empty_replay: bool = False) -> None:
        self.allow_empty_replay = allow_empty_replay

    def memory(self, scenario, cfg, actor_config, critic_config) -> dict[str, int]:
        n, k_pad = scenario.num_agents, actor_config.k_pad
        width = local_dim(k_pad, actor_config.relay, actor_config.finish)
        full = replay_bytes(cfg.buffer_size, n, width, k_pad, state_dim(n, critic_config.task_cap))
        # the buffer, its copy while replay.pt is written, one iteration's undo journal
        journal = full * min(1.0, cfg.num_envs * scenario.horizon / cfg.buffer_size)
        return {"--maddpg buffer_size": int(2 * full + journal)}

    def make_learner(self, spec, scenario, cfg, actor_config, critic_config, seed, out, saved):
        actor = spec.make_actor(actor_config, scenario)
        critic = spec.make_critic(critic_config, scenario)
        learner = MADDPGLearner(
            actor,
            critic,
            copy.deepcopy(actor),
            copy.deepcopy(critic),
            torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr),
            torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr),
            torch.Generator().manual_seed(seed),
        )
        self.cfg = cfg
        self.k_pad, self.cap = actor_config.k_pad, critic_config.task_cap
        n = scenario.num_agents
        self.buffer = ReplayBuffer(
            cfg.buffer_size,
            n,
            local_dim(self.k_pad, actor_config.relay, actor_config.finish),
            self.k_pad,
            state_dim(n, self.cap),
        )
        if cfg.bc_teacher:  # a bad teacher name fails before any work
            imitation_teacher(cfg.bc_teacher, cfg.bc_relayed, scenario)
        if saved is not None:
            learner.load_state_dict(saved)
            _load_replay(
                self.buffer, Path(out) / REPLAY, saved["iteration"], self.allow_empty_replay
            )
        return learner

    def collect(self, env, learner, seeds, env_steps):
        self.buffer.mark()  # an interrupted iteration's transitions can be taken out again
        cfg = self.cfg
        teacher_envs = dagger_teacher_envs(env, env_steps, cfg.bc_iterations)
        teacher = None
        if teacher_envs is not None:
            teacher = imitation_teacher(cfg.bc_teacher, cfg.bc_relayed, env.cfg)
        labels, episode, diag = collect(
            env, learner, self.buffer, seeds, env_steps, cfg, self.k_pad, self.cap,
            teacher, teacher_envs or 0,
        )  # fmt: skip
        if teacher_envs is not None:
            diag["bc/teacher_fraction"] = teacher_envs / env.num_envs
        return labels, episode, diag

    def update(self, labels, learner):
        if labels is None:  # no imitation this iteration (collect returned no labels)
            return _update(self.buffer, learner, self.k_pad, self.cfg)
        # imitation: the actor fitted to the teacher's labels, then the critic's TD steps
        # (the target actor follows the fitted actor)
        return {
            **imitate(labels, learner, self.cfg),
            **_update(self.buffer, learner, self.k_pad, self.cfg, actor_step=False),
        }

    def after_eval(self, learner) -> None:
        learner.actor.pop_counters()

    def after_save(self, snapshot, out, complete) -> None:
        # the replay goes with the checkpoint holding exactly its data: an interrupted
        # iteration's transitions are taken out first
        if not complete:
            self.buffer.rollback()
        payload = {"iteration": snapshot["iteration"], "buffer": self.buffer.state_dict()}
        save_checkpoint(payload, Path(out) / REPLAY)


# ---------------------------------------------------------------------- collect / update
def collect(
    env: SwarmEnv,
    learner: MADDPGLearner,
    buffer: ReplayBuffer,
    seeds: list[int],
    env_steps: int,
    cfg: MADDPGConfig,
    k_pad: int,
    task_cap: int,
    teacher: Policy | None = None,
    teacher_envs: int = 0,
) -> tuple[dict[str, torch.Tensor] | None, dict[str, torch.Tensor], dict[str, float]]:
    """One batch of episodes with exploration actions (:func:`~stagrl.algorithms.maddpg.
    explore`, epsilon from the env steps so far); every step's E joint transitions go into
    ``buffer``. Returns the imitation labels (None without a ``teacher``),
    ``info["episode"]`` and diagnostics (decision fraction, epsilon, zero-padding drops).

    With a ``teacher`` it labels every decision (free agents with a choice) and acts in the
    first ``teacher_envs`` envs (DAgger mixing), seeing only the tasks of the actor's K_pad
    slots; the labels are the deciding agents' inputs
    ``local`` [R, D] and ``amask`` [R, K_pad+1] and the teacher's ``action`` [R]. A label
    the actor's mask forbids is dropped (``bc/illegal_labels`` counts them)."""
    actor = learner.actor
    obs = env.reset(seeds=seeds)
    e = env.num_envs
    x, amask, dropped = actor.encode(obs)
    state, g_dropped = global_input(obs, task_cap)
    free = obs["free"]
    sums = {"decisions": 0.0, "agent_steps": 0.0, "dropped": 0.0, "observed": 0.0, "g_drop": 0.0}
    info: dict[str, Any] = {}
    eps = epsilon(env_steps, cfg)
    rows: dict[str, list[torch.Tensor]] = {"local": [], "amask": [], "action": []}
    illegal = 0
    if teacher is not None:
        teacher.reset(e, seeds)
        by_teacher = (torch.arange(e) < teacher_envs).unsqueeze(1)  # [E, 1]
    actor.eval()
    with torch.no_grad():
        for t in range(env.cfg.horizon):
            eps = epsilon(env_steps + t * e, cfg)
            logits = actor.padded_logits(x, amask)  # [E, N, K_pad+1]
            actions = explore(logits, amask, eps, learner.generator)  # [E, N]
            decides = decision_mask(free, amask)  # [E, N]
            if teacher is not None:  # label every decision; the teacher acts in some envs
                label, bad = _teacher_labels(teacher, obs, x, amask, decides, k_pad, rows)
                illegal += bad
                actions = torch.where(by_teacher, label, actions)
            sums["decisions"] += float(decides.sum())
            sums["agent_steps"] += free.numel()
            sums["dropped"] += float(dropped.sum())
            sums["observed"] += float(obs["task_mask"].sum())
            sums["g_drop"] += float(g_dropped.sum())
            next_obs, reward, done, info = env.step(actions)
            nx, namask, dropped = actor.encode(next_obs)
            nstate, g_dropped = global_input(next_obs, task_cap)
            nfree = next_obs["free"]
            buffer.add(
                {
                    "local": x, "amask": amask, "free": free, "state": state,
                    "action": actions, "reward": reward, "done": done,
                    "next_local": nx, "next_amask": namask, "next_free": nfree,
                    "next_state": nstate,
                }
            )  # fmt: skip
            obs, x, amask, state, free = next_obs, nx, namask, nstate, nfree
            if bool(done.all()):
                break
    if "episode" not in info:
        raise RuntimeError("the rollout ended before the episodes did (no info['episode'])")
    diag = {
        "decision_fraction": sums["decisions"] / max(sums["agent_steps"], 1.0),
        "explore/epsilon": eps,  # not in COLUMNS: TensorBoard only (so are the pad/ keys)
        "pad/dropped_tasks": sums["dropped"],
        "pad/observed_tasks": sums["observed"],
        "pad/dropped_global_tasks": sums["g_drop"],
    }
    if teacher is None:
        return None, info["episode"], diag
    diag["bc/illegal_labels"] = float(illegal)
    return {k: torch.cat(v) for k, v in rows.items()}, info["episode"], diag


def _teacher_labels(
    teacher: Policy,
    obs: dict[str, torch.Tensor],
    x: torch.Tensor,
    amask: torch.Tensor,
    decides: torch.Tensor,
    k_pad: int,
    rows: dict[str, list[torch.Tensor]],
) -> tuple[torch.Tensor, int]:
    """The teacher's actions ``[E, N]`` for one step of :func:`collect`, with its legal
    labels of the deciding agents appended to ``rows``; and the number of illegal ones."""
    # the teacher sees the actor's K_pad slots only (nearest first; the others are dropped
    # by the actor's padding), so its actions are the actor's too
    seen = obs["task_mask"] & (torch.arange(obs["task_mask"].shape[-1]) < k_pad)
    label = teacher.act({**obs, "task_mask": seen})  # [E, N]
    legal = amask.gather(-1, label.unsqueeze(-1)).squeeze(-1)  # [E, N]
    illegal = int((decides & ~legal).sum())
    keep = decides & legal
    rows["local"].append(x[keep])
    rows["amask"].append(amask[keep])
    rows["action"].append(label[keep])
    return label, illegal


def imitate(
    labels: dict[str, torch.Tensor], learner: MADDPGLearner, cfg: MADDPGConfig
) -> dict[str, float]:
    """Behaviour cloning of the actor on one iteration's labelled decisions
    (:func:`collect`'s ``labels``): ``cfg.bc_epochs`` shuffled passes of cross-entropy in
    minibatches of ``cfg.batch_size`` rows. Returns the mean ``loss_bc`` and
    ``bc/agreement``, scored in the first pass, each row before the actor was fitted to it."""
    actor, optim = learner.actor, learner.actor_optim
    total = labels["action"].shape[0]
    if total == 0:
        return {}
    actor.train()
    for group in optim.param_groups:
        group["lr"] = cfg.bc_lr or cfg.actor_lr
    means, agree = Means(), 0.0
    for epoch in range(cfg.bc_epochs):
        order = torch.randperm(total, generator=learner.generator)
        for idx in order.split(cfg.batch_size):
            logits = actor.padded_logits(labels["local"][idx], labels["amask"][idx])
            terms = bc_loss(logits.unsqueeze(1), labels["action"][idx])  # [B, 1, K+1]
            if epoch == 0:
                agree += float(terms["agreement"]) * idx.numel()
            adam_step(actor, optim, terms["loss_bc"], cfg.max_grad_norm, "in the imitation update")
            means.add({"loss_bc": terms["loss_bc"]})
    for group in optim.param_groups:
        group["lr"] = cfg.actor_lr
    return {**means.result(), "bc/agreement": agree / total}


def _update(
    buffer: ReplayBuffer,
    learner: MADDPGLearner,
    k_pad: int,
    cfg: MADDPGConfig,
    actor_step: bool = True,
) -> dict[str, float]:
    """``updates_per_iteration`` gradient steps (critic only without ``actor_step``) once
    the buffer holds ``learning_starts`` (and at least a batch of) joint transitions; the
    means of their terms."""
    if len(buffer) < max(cfg.learning_starts, cfg.batch_size):
        return {}
    for net in (learner.actor, learner.critic):
        net.train()
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    for _ in range(cfg.updates_per_iteration):
        batch = buffer.sample(cfg.batch_size, learner.generator)
        terms = maddpg_step(
            batch, learner.nets, learner.optims, k_pad, cfg, learner.generator, actor_step
        )
        for key, value in terms.items():
            sums[key] = sums.get(key, 0.0) + value
            counts[key] = counts.get(key, 0) + 1
    out = {key: value / counts[key] for key, value in sums.items()}
    out.pop("decision_fraction", None)  # the CSV's decision_fraction is the rollout's
    return out


def _load_replay(buffer: ReplayBuffer, path: Path, iteration: int, allow_empty: bool) -> None:
    """Refill ``buffer`` from ``path``, written with the checkpoint of ``iteration``; a
    missing or mismatched file is an error unless ``allow_empty``."""
    accept = "--allow-empty-replay resumes with an empty replay buffer"
    if not path.is_file():
        if not allow_empty:
            raise ValueError(f"replay buffer {path} is missing; {accept}")
        print(f"stagrl: {path} not found; resuming with an empty replay buffer", file=sys.stderr)
        return
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"replay buffer {path} is corrupt ({type(exc).__name__})") from exc
    if data.get("iteration") != iteration:
        if not allow_empty:
            raise ValueError(
                f"replay buffer {path} is from iteration {data.get('iteration')}, the "
                f"checkpoint from {iteration} (killed between the two writes); {accept}"
            )
        print(
            f"stagrl: {path} is from iteration {data.get('iteration')}, the checkpoint from "
            f"{iteration}; resuming with an empty replay buffer",
            file=sys.stderr,
        )
        return
    buffer.load_state_dict(data["buffer"])

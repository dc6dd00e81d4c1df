"""Train the MADDPG baseline (paper section 4.2) with the STA-GRL run machinery.

Same run folder, CLI, ``progress.csv`` columns, held-out evaluation, atomic checkpoints,
resume and NaN guard as ``stagrl.experiments.train`` (imported from there, not copied);
only the learner differs. One iteration: collect E whole episodes side by side (the same
episode seeds as PPO's iteration i), every env step's E joint transitions into the replay
buffer, then ``updates_per_iteration`` MADDPG gradient steps (``stagrl.algorithms.maddpg``).
So ``iterations`` counts the same env steps as PPO: 64 iterations x 8 envs x 300 steps =
153,600 env steps.

Checkpoint: the ``stagrl-checkpoint`` format with ``maddpg`` (the MADDPGConfig) in place
of ``ppo`` and the target networks ``target_actor`` / ``target_critic`` beside the nets.
The replay buffer is too large for it (up to ~2.5 GB at the defaults), so it goes to
``out_dir/replay.pt`` whenever the checkpoint is written to disk; ``resume`` reloads it when
it belongs to the checkpoint's iteration (otherwise it says so and starts with an empty
buffer, filled again before updates resume).
"""

from __future__ import annotations

import copy
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from stagrl.algorithms import get_algorithm
from stagrl.algorithms.maddpg import (
    MADDPGConfig,
    ReplayBuffer,
    decision_mask,
    epsilon,
    explore,
    maddpg_step,
)
from stagrl.algorithms.ppo import NonFiniteError, check_parameters
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.train import (
    CHECKPOINT,
    PROGRESS,
    _check_budget,
    _episode_means,
    _Log,
    _resolve_configs,
    _set_rng,
    checkpoint_payload,
    evaluate_actor,
    save_checkpoint,
    train_seeds,
)
from stagrl.models.mlp import global_input, local_dim, local_input, state_dim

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
        import random

        np_state = np.random.get_state()
        return {
            **{k: v.state_dict() for k, v in self.nets.items()},
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "rng": {
                "generator": self.generator.get_state(),
                "torch": torch.get_rng_state(),
                "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
                "python": random.getstate(),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for key, net in self.nets.items():
            net.load_state_dict(state[key])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        _set_rng(state["rng"], self.generator)


# ---------------------------------------------------------------------- the loop
def train_maddpg(
    algo: str = "maddpg",
    scenario: ScenarioConfig | None = None,
    maddpg_config: MADDPGConfig | None = None,
    actor_config: Any = None,
    critic_config: Any = None,
    out_dir: str | os.PathLike[str] = "runs/maddpg",
    minutes: float | None = None,
    iterations: int | None = None,
    seed: int = 0,
    resume: bool = False,
    progress: bool = True,
    *,
    eval_every: int = 10,
    eval_episodes: int = 16,
    checkpoint_every_s: float = 300.0,
) -> dict[str, Any]:
    """Train MADDPG until ``iterations`` iterations or ``minutes`` in all (as
    :func:`stagrl.experiments.train.train`, whose return value this mirrors)."""
    # -- setup: check arguments, resolve configs (from the checkpoint on resume)
    spec = get_algorithm(algo)
    if spec.trainer != "maddpg":
        raise ValueError(f"{algo} is not trained with MADDPG (see stagrl.experiments.train)")
    _check_budget(minutes, iterations, seed, eval_every, eval_episodes, checkpoint_every_s)
    out = Path(out_dir)
    ckpt_path, csv_path, replay_path = out / CHECKPOINT, out / PROGRESS, out / REPLAY
    saved, scenario, cfg, actor_config, critic_config = _resolve_configs(
        out, resume, algo, seed, spec, scenario, maddpg_config, actor_config, critic_config,
        ("MADDPG config", "maddpg", MADDPGConfig),
    )  # fmt: skip

    # -- models, targets, optimisers, RNG, replay buffer
    torch.manual_seed(seed)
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
    k_pad, cap, n = actor_config.k_pad, critic_config.task_cap, scenario.num_agents
    buffer = ReplayBuffer(cfg.buffer_size, n, local_dim(k_pad), k_pad, state_dim(n, cap))
    it, env_steps, wall_before = 0, 0, 0.0
    if saved is not None:
        learner.load_state_dict(saved)
        it, env_steps, wall_before = saved["iteration"], saved["env_steps"], saved["wall_s"]
        _load_replay(buffer, replay_path, it)
    configs = {
        "algo": algo,
        "seed": seed,
        "scenario": scenario.to_dict(),
        "maddpg": cfg.to_dict(),
        "actor_config": actor_config.to_dict(),
        "critic_config": critic_config.to_dict(),
    }
    log = _Log(out, csv_path, it, resume)
    env = SwarmEnv(scenario, num_envs=cfg.num_envs)
    nets = learner.nets
    t_start = time.perf_counter()

    def wall() -> float:
        return wall_before + time.perf_counter() - t_start

    def save(snapshot: dict[str, Any], with_replay: bool) -> None:
        save_checkpoint(snapshot, ckpt_path)
        if with_replay:
            payload = {"iteration": snapshot["iteration"], "buffer": buffer.state_dict()}
            save_checkpoint(payload, replay_path)

    snapshot = checkpoint_payload(configs, learner, it, env_steps, wall())  # type: ignore[arg-type]
    on_disk, last_save = it, time.perf_counter()
    clean = True  # the replay buffer matches the snapshot (False while an iteration runs)
    row: dict[str, Any] = {}
    bar = tqdm(
        total=iterations, initial=it, unit="it", desc=algo, disable=not progress, dynamic_ncols=True
    )
    try:
        while (iterations is None or it < iterations) and (
            minutes is None or wall() < 60.0 * minutes
        ):
            check_parameters(nets, f" before iteration {it + 1}")
            clean = False

            # -- collect: E episodes with exploration, every joint transition into the replay
            t0 = time.perf_counter()
            seeds = train_seeds(seed, it, cfg.num_envs)
            episode, diag = collect(env, learner, buffer, seeds, env_steps, cfg, k_pad, cap)
            t1 = time.perf_counter()

            # -- update: MADDPG gradient steps on replayed minibatches
            stats = _update(buffer, learner, k_pad, cfg)
            check_parameters(nets, f" after iteration {it + 1}")
            t2 = time.perf_counter()
            it += 1
            env_steps += env.cfg.horizon * cfg.num_envs

            # -- evaluate: argmax actions on held-out seeds
            done = (iterations is not None and it >= iterations) or (
                minutes is not None and wall() >= 60.0 * minutes
            )
            evaluation: dict[str, float] = {}
            if eval_every and (it % eval_every == 0 or done):
                evaluation = evaluate_actor(actor, scenario, eval_episodes)
                actor.pop_counters()
            t3 = time.perf_counter()

            # -- log (PPO-only columns stay empty)
            row = {
                "iteration": it,
                "env_steps": env_steps,
                "wall_s": round(wall(), 2),
                **_episode_means(episode),
                **{
                    k.replace("loss_", "loss/").replace("grad_norm_", "grad_norm/"): v
                    for k, v in stats.items()
                },
                **diag,
                "time/rollout_s": t1 - t0,
                "time/update_s": t2 - t1,
                "time/eval_s": t3 - t2,
                **{f"eval/{k}": v for k, v in evaluation.items()},
            }
            log.write(row)
            bar.update(1)
            bar.set_postfix(tcr=f"{row['tcr']:.1f}", eval_tcr=log.last_eval, refresh=False)

            # -- checkpoint: in memory every iteration, on disk every few minutes and at the end
            snapshot = checkpoint_payload(configs, learner, it, env_steps, wall())  # type: ignore[arg-type]
            clean = True
            if done or time.perf_counter() - last_save >= checkpoint_every_s:
                save(snapshot, with_replay=True)
                on_disk, last_save = it, time.perf_counter()
    except NonFiniteError as exc:
        # the replay now holds the failed iteration's data: only the checkpoint is written
        if snapshot["iteration"] > on_disk or not ckpt_path.exists():
            save(snapshot, with_replay=False)
        raise NonFiniteError(
            f"training stopped: {exc}; last good checkpoint {ckpt_path} "
            f"(iteration {snapshot['iteration']})"
        ) from None
    except KeyboardInterrupt:
        if snapshot["iteration"] > on_disk or not ckpt_path.exists():
            save(snapshot, with_replay=clean)
        raise
    finally:
        bar.close()
        log.close()
    if snapshot["iteration"] > on_disk or not ckpt_path.exists():
        save(snapshot, with_replay=True)
    return {
        "iteration": it,
        "env_steps": env_steps,
        "wall_s": wall(),
        "checkpoint": str(ckpt_path),
        "last": row,
    }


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
) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """One batch of episodes with exploration actions (:func:`~stagrl.algorithms.maddpg.
    explore`, epsilon from the env steps so far); every step's E joint transitions go into
    ``buffer``. Returns ``info["episode"]`` and diagnostics (decision fraction, epsilon,
    zero-padding drops)."""
    actor = learner.actor
    obs = env.reset(seeds=seeds)
    e = env.num_envs
    x, amask, dropped = local_input(obs, k_pad)
    state, g_dropped = global_input(obs, task_cap)
    free = obs["free"]
    sums = {"decisions": 0.0, "agent_steps": 0.0, "dropped": 0.0, "observed": 0.0, "g_drop": 0.0}
    info: dict[str, Any] = {}
    eps = epsilon(env_steps, cfg)
    actor.eval()
    with torch.no_grad():
        for t in range(env.cfg.horizon):
            eps = epsilon(env_steps + t * e, cfg)
            logits = actor.padded_logits(x, amask)  # [E, N, K_pad+1]
            actions = explore(logits, amask, eps, learner.generator)  # [E, N]
            sums["decisions"] += float(decision_mask(free, amask).sum())
            sums["agent_steps"] += free.numel()
            sums["dropped"] += float(dropped.sum())
            sums["observed"] += float(obs["task_mask"].sum())
            sums["g_drop"] += float(g_dropped.sum())
            next_obs, reward, done, info = env.step(actions)
            nx, namask, dropped = local_input(next_obs, k_pad)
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
    return info["episode"], diag


def _update(
    buffer: ReplayBuffer, learner: MADDPGLearner, k_pad: int, cfg: MADDPGConfig
) -> dict[str, float]:
    """``updates_per_iteration`` gradient steps once the buffer holds ``learning_starts``
    (and at least a batch of) joint transitions; the means of their terms."""
    if len(buffer) < max(cfg.learning_starts, cfg.batch_size):
        return {}
    for net in (learner.actor, learner.critic):
        net.train()
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    for _ in range(cfg.updates_per_iteration):
        batch = buffer.sample(cfg.batch_size, learner.generator)
        terms = maddpg_step(batch, learner.nets, learner.optims, k_pad, cfg, learner.generator)
        for key, value in terms.items():
            sums[key] = sums.get(key, 0.0) + value
            counts[key] = counts.get(key, 0) + 1
    out = {key: value / counts[key] for key, value in sums.items()}
    out.pop("decision_fraction", None)  # the CSV's decision_fraction is the rollout's
    return out


def _load_replay(buffer: ReplayBuffer, path: Path, iteration: int) -> None:
    """Refill ``buffer`` from ``path`` when it was written with the checkpoint."""
    if not path.is_file():
        print(f"stagrl: {path} not found; resuming with an empty replay buffer", file=sys.stderr)
        return
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"replay buffer {path} is corrupt ({type(exc).__name__})") from exc
    if data.get("iteration") != iteration:
        print(
            f"stagrl: {path} is from iteration {data.get('iteration')}, the checkpoint from "
            f"{iteration}; resuming with an empty replay buffer",
            file=sys.stderr,
        )
        return
    buffer.load_state_dict(data["buffer"])

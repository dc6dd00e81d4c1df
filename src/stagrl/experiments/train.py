"""Train an allocator with PPO (paper section 3.5) on batched ``SwarmEnv`` rollouts.

One iteration: collect E whole episodes side by side (E = ``PPOConfig.num_envs``; episode
seeds ``seed * 10_000 + i * E + e`` for the i-th iteration, taken modulo ``EVAL_SEED`` so
they stay below it), GAE per agent, PPO epochs over data chunks, every ``eval_every``
iterations a greedy evaluation on held-out seeds ``EVAL_SEED, EVAL_SEED + 1, ...``, one
row in ``out_dir/progress.csv`` (and TensorBoard under ``out_dir/tb`` when installed),
and an atomic ``out_dir/checkpoint.pt`` every ``checkpoint_every_s`` and at the end.

``iterations`` and ``minutes`` are totals over the run, counting time before a resume, so
rerunning an interrupted command with ``resume=True`` finishes the same run. A NaN or an
infinity in a loss or a parameter stops training with :class:`NonFiniteError` (a
``ValueError``) and leaves the last good checkpoint. Which models an algorithm trains is
looked up in ``stagrl.algorithms.ALGORITHMS``; the PPO code is the same for all.
"""

from __future__ import annotations

import copy
import csv
import math
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from stagrl import __version__
from stagrl.algorithms import get_algorithm
from stagrl.algorithms.buffers import Rollout, RolloutBuffer
from stagrl.algorithms.decisions import DecisionBuffer, DecisionRollout, decision_mask
from stagrl.algorithms.ppo import (
    NonFiniteError,
    PPOConfig,
    ValueNormalizer,
    check_parameters,
    decision_update,
    log_prob_entropy,
    ppo_update,
    prepare,
    prepare_decisions,
)
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.evaluate import EVAL_SEED, run_episodes
from stagrl.policies.learned import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    LearnedPolicy,
    obs_layout,
    read_checkpoint,
)
from stagrl.utils import atomic_write, is_int

# ablation name -> (which config, field changes); the paper's Table 4 rows, then ours
ABLATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "no-gate": ("actor", {"gate": False}),
    "standard-gcn": ("critic", {"beta": 0.0}),
    "no-edges": ("actor", {"edge_features": False}),
    "zero-padding": ("actor", {"masking": False}),
    "no-intent": ("actor", {"intent": False}),  # the paper's observation (no obs["claims"])
}

COLUMNS = (
    "iteration",
    "env_steps",
    "wall_s",
    "episode_return",
    "tcr",
    "art",
    "acr",
    "loss/policy",
    "loss/value",
    "loss/entropy",
    "loss/grad_penalty",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "explained_variance",
    "grad_norm/actor",
    "grad_norm/critic",
    "decision_fraction",
    "time/rollout_s",
    "time/update_s",
    "time/eval_s",
    "eval/tcr",
    "eval/art",
    "eval/acr",
    "eval/return",
)
CHECKPOINT = "checkpoint.pt"
PROGRESS = "progress.csv"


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
    if which == "actor":
        return type(actor_config).from_dict({**actor_config.to_dict(), **changes}), critic_config
    return actor_config, type(critic_config).from_dict({**critic_config.to_dict(), **changes})


def train_seeds(seed: int, iteration: int, num_envs: int) -> list[int]:
    """Episode seeds of the ``iteration``-th iteration (0-based): all below ``EVAL_SEED``."""
    return [(seed * 10_000 + iteration * num_envs + e) % EVAL_SEED for e in range(num_envs)]


# ---------------------------------------------------------------------- the loop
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
    progress: bool = True,
    *,
    eval_every: int = 10,
    eval_episodes: int = 16,
    checkpoint_every_s: float = 300.0,
) -> dict[str, Any]:
    """Train ``algo`` until ``iterations`` iterations or ``minutes`` of training in all (both
    None: until interrupted). Returns ``{"iteration", "env_steps", "wall_s", "checkpoint",
    "last": last CSV row}``. ``eval_every=0`` turns evaluation off."""
    # -- setup: check arguments, resolve configs (from the checkpoint on resume)
    spec = get_algorithm(algo)
    if spec.trainer != "ppo":
        raise ValueError(f"{algo} is not trained with PPO (see stagrl.experiments.train_maddpg)")
    _check_budget(minutes, iterations, seed, eval_every, eval_episodes, checkpoint_every_s)
    out = Path(out_dir)
    ckpt_path, csv_path = out / CHECKPOINT, out / PROGRESS
    saved, scenario, cfg, actor_config, critic_config = _resolve_configs(
        out, resume, algo, seed, spec, scenario, ppo_config, actor_config, critic_config
    )

    # -- models, optimisers (Adam, one per network: eq. 29 and 30 are minimised apart), RNG
    torch.manual_seed(seed)
    actor = spec.make_actor(actor_config, scenario)
    critic = spec.make_critic(critic_config, scenario)
    learner = Learner(
        actor,
        critic,
        torch.optim.Adam(actor.parameters(), lr=cfg.lr, eps=cfg.adam_eps),
        torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr, eps=cfg.adam_eps),
        ValueNormalizer(cfg.value_norm),
        torch.Generator().manual_seed(seed),
    )
    it, env_steps, wall_before = 0, 0, 0.0
    if saved is not None:
        learner.load_state_dict(saved)
        it, env_steps, wall_before = saved["iteration"], saved["env_steps"], saved["wall_s"]
    configs = {
        "algo": algo,
        "seed": seed,
        "scenario": scenario.to_dict(),
        "ppo": cfg.to_dict(),
        "actor_config": actor_config.to_dict(),
        "critic_config": critic_config.to_dict(),
    }
    log = _Log(out, csv_path, it, resume)
    env = SwarmEnv(scenario, num_envs=cfg.num_envs)
    nets = {"actor": actor, "critic": critic}
    t_start = time.perf_counter()

    def wall() -> float:
        return wall_before + time.perf_counter() - t_start

    snapshot = checkpoint_payload(configs, learner, it, env_steps, wall())
    on_disk, last_save = it, time.perf_counter()
    row: dict[str, Any] = {}
    bar = tqdm(
        total=iterations, initial=it, unit="it", desc=algo, disable=not progress, dynamic_ncols=True
    )
    try:
        while (iterations is None or it < iterations) and (
            minutes is None or wall() < 60.0 * minutes
        ):
            check_parameters(nets, f" before iteration {it + 1}")

            # -- collect: E episodes, the whole horizon, actions sampled from pi_old
            t0 = time.perf_counter()
            seeds = train_seeds(seed, it, cfg.num_envs)
            pop_counters(actor)  # actor-side counters (zero-padding drops): this rollout's only
            if cfg.engine == "decision":
                rollout, episode = collect_decisions(env, learner, seeds)
            else:
                rollout, episode = collect(env, learner, cfg.chunk_length, seeds)
            counters = pop_counters(actor)
            t1 = time.perf_counter()

            # -- GAE (eq. 26-27; per decision or per step), value and advantage normalisation
            # -- update: PPO epochs (eq. 25-30)
            if cfg.engine == "decision":
                diag = prepare_decisions(rollout, learner.value_norm, cfg)
                stats = decision_update(rollout, *learner.parts(), cfg)
            else:
                diag = prepare(rollout, learner.value_norm, cfg)
                stats = ppo_update(rollout, *learner.parts(), cfg)
            check_parameters(nets, f" after iteration {it + 1}")
            t2 = time.perf_counter()
            it += 1
            env_steps += rollout.rewards.shape[0] * rollout.rewards.shape[1]

            # -- evaluate: greedy actions on held-out seeds
            done = (iterations is not None and it >= iterations) or (
                minutes is not None and wall() >= 60.0 * minutes
            )
            evaluation: dict[str, float] = {}
            if eval_every and (it % eval_every == 0 or done):
                evaluation = evaluate_actor(actor, scenario, eval_episodes)
            t3 = time.perf_counter()

            # -- log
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
                **counters,  # not in COLUMNS: TensorBoard only
            }
            log.write(row)
            bar.update(1)
            bar.set_postfix(tcr=f"{row['tcr']:.1f}", eval_tcr=log.last_eval, refresh=False)

            # -- checkpoint: in memory every iteration, on disk every few minutes and at the end
            snapshot = checkpoint_payload(configs, learner, it, env_steps, wall())
            if done or time.perf_counter() - last_save >= checkpoint_every_s:
                save_checkpoint(snapshot, ckpt_path)
                on_disk, last_save = it, time.perf_counter()
    except NonFiniteError as exc:
        if snapshot["iteration"] > on_disk or not ckpt_path.exists():
            save_checkpoint(snapshot, ckpt_path)
        raise NonFiniteError(
            f"training stopped: {exc}; last good checkpoint {ckpt_path} "
            f"(iteration {snapshot['iteration']})"
        ) from None
    except KeyboardInterrupt:
        if snapshot["iteration"] > on_disk or not ckpt_path.exists():
            save_checkpoint(snapshot, ckpt_path)
        raise
    finally:
        bar.close()
        log.close()
    if snapshot["iteration"] > on_disk or not ckpt_path.exists():
        save_checkpoint(snapshot, ckpt_path)
    return {
        "iteration": it,
        "env_steps": env_steps,
        "wall_s": wall(),
        "checkpoint": str(ckpt_path),
        "last": row,
    }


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
    env: SwarmEnv, learner: Learner, seeds: list[int]
) -> tuple[DecisionRollout, dict[str, torch.Tensor]]:
    """Roll out one batch of episodes (actions sampled from the actor, the same draws as
    :func:`collect`) keeping only the decision points; the critic runs only on the graphs
    where some agent decides. Returns the :class:`DecisionRollout` and ``info["episode"]``."""
    actor, critic, value_norm = learner.actor, learner.critic, learner.value_norm
    obs = env.reset(seeds=seeds)
    e, n = obs["agent"].shape[:2]
    state = actor.initial_state(e, n)
    reset = torch.ones(e, dtype=torch.bool)  # [E]
    buffer = DecisionBuffer()
    keys = DecisionBuffer.graph_keys(obs)
    info: dict[str, Any] = {}
    actor.eval()
    critic.eval()
    with torch.inference_mode():
        for _ in range(env.cfg.horizon):
            logits, next_state, _ = actor(obs, state, reset)  # [E, N, K+1]
            probs = torch.softmax(logits, -1).reshape(e * n, -1)
            actions = torch.multinomial(probs, 1, generator=learner.generator).reshape(e, n)
            logp, _ = log_prob_entropy(logits, actions)  # [E, N]
            decides = decision_mask(obs)  # [E, N]
            graphs = decides.any(1)  # [E]
            if bool(graphs.any()):
                values = value_norm.denormalize(critic({k: obs[k][graphs] for k in keys}))
            else:
                values = logp.new_zeros(0, n)  # [G_t, N]
            buffer.add(obs, state, reset, decides, actions, logp, values)
            next_obs, reward, done, info = env.step(actions)
            buffer.add_step(reward, done)
            obs, state, reset = next_obs, next_state, done
            if bool(done.all()):
                break
    if "episode" not in info:
        raise RuntimeError("the rollout ended before the episodes did (no info['episode'])")
    return buffer.finish(), info["episode"]


def evaluate_actor(
    actor: torch.nn.Module, scenario: ScenarioConfig, episodes: int
) -> dict[str, float]:
    """Greedy (argmax) episodes on seeds ``EVAL_SEED, ...``: mean tcr, art, acr, return."""
    policy = LearnedPolicy.from_actor(scenario, actor, deterministic=True)
    actor.eval()
    res = run_episodes(policy, scenario, episodes, EVAL_SEED, num_envs=episodes, progress=False)
    return {k: _nanmean(torch.from_numpy(res[k])) for k in ("tcr", "art", "acr", "return")}


# ---------------------------------------------------------------------- checkpoints
def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """``torch.save`` to a temporary file in the same folder, then an atomic rename: a
    crash never leaves a half-written checkpoint, and the old one stays until replaced."""
    return atomic_write(path, lambda fh: torch.save(payload, fh), binary=True)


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

    def state_dict(self) -> dict[str, Any]:
        np_state = np.random.get_state()
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "rng": {
                "generator": self.generator.get_state(),
                "torch": torch.get_rng_state(),
                "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
                "python": random.getstate(),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.value_norm.load_state_dict(state["value_norm"])
        _set_rng(state["rng"], self.generator)


def checkpoint_payload(
    configs: dict[str, Any], learner: Learner, iteration: int, env_steps: int, wall_s: float
) -> dict[str, Any]:
    """The checkpoint dict (a deep copy: later training does not change it). ``configs``
    holds ``algo``, ``seed`` and the four configs as dicts (keys ``scenario``, ``ppo``,
    ``actor_config``, ``critic_config``)."""
    return copy.deepcopy(
        {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "stagrl_version": __version__,
            "torch_version": str(torch.__version__),
            "obs_layout": obs_layout(),
            **configs,
            "iteration": iteration,
            "env_steps": env_steps,
            "wall_s": wall_s,
            **learner.state_dict(),
        }
    )


def _set_rng(state: dict[str, Any], generator: torch.Generator) -> None:
    generator.set_state(state["generator"])
    torch.set_rng_state(state["torch"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def pop_counters(module: torch.nn.Module) -> dict[str, float]:
    """The module's counters since the last call (``pop_counters()``, e.g. the MLP actor's
    zero-padding drops); ``{}`` for modules without any."""
    pop = getattr(module, "pop_counters", None)
    return pop() if callable(pop) else {}


def _resolve_configs(
    out, resume, algo, seed, spec, scenario, algo_cfg, actor_config, critic_config,
    algo_config=("PPO config", "ppo", PPOConfig),
):  # fmt: skip
    """The run's checkpoint (``None`` for a new run) and its configs: taken from the
    checkpoint on resume (given ones must match), defaults otherwise, input widths
    calibrated for a new run of an algorithm that needs it; creates ``out``.
    ``algo_config``: (name, checkpoint key, class) of the trainer's own config."""
    ckpt_path = out / CHECKPOINT
    saved: dict[str, Any] | None = None
    if resume:
        saved = read_checkpoint(ckpt_path, algo=algo)
        scenario, algo_cfg, actor_config, critic_config = _match_saved(
            saved, seed, scenario, algo_cfg, actor_config, critic_config, spec, algo_config
        )
    elif ckpt_path.exists():
        raise ValueError(
            f"{out} already holds a run ({CHECKPOINT}); resume it or use another output folder"
        )
    kind = algo_config[2]
    scenario = scenario if scenario is not None else ScenarioConfig()
    cfg = algo_cfg if algo_cfg is not None else kind()
    actor_config = actor_config if actor_config is not None else spec.actor_config()
    critic_config = critic_config if critic_config is not None else spec.critic_config()
    if saved is None and spec.calibrate is not None:
        # fixed input widths (MLP baselines): measured once, recorded in the configs
        actor_config, critic_config = spec.calibrate(
            actor_config, critic_config, scenario, train_seeds(seed, 0, cfg.num_envs)
        )
    for name, value, want in (
        ("scenario", scenario, ScenarioConfig),
        (f"{algo_config[1]}_config", cfg, kind),
        ("actor_config", actor_config, spec.actor_config),
        ("critic_config", critic_config, spec.critic_config),
    ):
        if not isinstance(value, want):
            raise ValueError(f"{name} must be a {want.__name__}, got {type(value).__name__}")
    out.mkdir(parents=True, exist_ok=True)
    return saved, scenario, cfg, actor_config, critic_config


def _match_saved(
    saved, seed, scenario, ppo_config, actor_config, critic_config, spec,
    algo_config=("PPO config", "ppo", PPOConfig),
):  # fmt: skip
    """Configs of the run being resumed; a given config must equal the saved one.
    ``algo_config``: (name, checkpoint key, class) of the trainer's own config."""
    if saved["seed"] != seed:
        raise ValueError(f"checkpoint was trained with seed {saved['seed']}, got seed {seed}")
    out = []
    for name, given, key, kind in (
        ("scenario", scenario, "scenario", ScenarioConfig),
        (algo_config[0], ppo_config, algo_config[1], algo_config[2]),
        ("actor config", actor_config, "actor_config", spec.actor_config),
        ("critic config", critic_config, "critic_config", spec.critic_config),
    ):
        stored_dict = dict(saved[key])
        if key == "ppo" and "engine" not in stored_dict:
            stored_dict["engine"] = "step"  # runs from before the decision engine
        stored = kind.from_dict(stored_dict)
        if given is not None and given.to_dict() != stored.to_dict():
            diff = [
                f"{k}={v!r} (checkpoint {stored.to_dict()[k]!r})"
                for k, v in given.to_dict().items()
                if stored.to_dict()[k] != v
            ]
            raise ValueError(f"checkpoint was trained with another {name}: {', '.join(diff)}")
        out.append(stored)
    return tuple(out)


# ---------------------------------------------------------------------- logging
class _Log:
    """``progress.csv`` (appended on resume, rows past the checkpoint dropped) and
    TensorBoard when it is installed."""

    def __init__(self, out: Path, csv_path: Path, iteration: int, resume: bool) -> None:
        rows: list[dict[str, str]] = []
        if resume and csv_path.exists():
            with csv_path.open(newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if int(r["iteration"]) <= iteration]
        tmp = csv_path.with_name(f".{csv_path.name}.tmp")
        with tmp.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, COLUMNS, extrasaction="ignore", restval="")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, csv_path)
        self.last_eval = next((r["eval/tcr"] for r in reversed(rows) if r.get("eval/tcr")), "-")
        self._fh = csv_path.open("a", newline="")
        self._csv = csv.DictWriter(self._fh, COLUMNS, extrasaction="ignore", restval="")
        self._tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            print(
                "stagrl: tensorboard is not installed; logging to progress.csv only",
                file=sys.stderr,
            )
        else:
            self._tb = SummaryWriter(str(out / "tb"), purge_step=iteration + 1)

    def write(self, row: dict[str, Any]) -> None:
        self._csv.writerow({k: _fmt(v) for k, v in row.items()})
        self._fh.flush()
        if "eval/tcr" in row:
            self.last_eval = f"{row['eval/tcr']:.1f}"
        if self._tb is not None:
            for key, value in row.items():
                if key != "iteration" and isinstance(value, int | float) and math.isfinite(value):
                    self._tb.add_scalar(key, value, row["iteration"])

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()


# ---------------------------------------------------------------------- helpers
def _episode_means(episode: dict[str, torch.Tensor]) -> dict[str, float]:
    """Training-episode means for the CSV (``episode_return``: the team return)."""
    keys = {"episode_return": "return", "tcr": "tcr", "art": "art", "acr": "acr"}
    return {k: _nanmean(episode[m]) for k, m in keys.items()}


def _nanmean(x: torch.Tensor) -> float:
    x = x.double()
    x = x[torch.isfinite(x)]
    return float(x.mean()) if x.numel() else math.nan


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def _check_budget(minutes, iterations, seed, eval_every, eval_episodes, checkpoint_every_s):
    if minutes is not None and not (
        isinstance(minutes, int | float)
        and not isinstance(minutes, bool)
        and math.isfinite(minutes)
        and minutes > 0
    ):
        raise ValueError(f"minutes must be a number > 0, got {minutes!r}")
    if iterations is not None and not (is_int(iterations) and iterations > 0):
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    if not (is_int(seed) and seed >= 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not (is_int(eval_every) and eval_every >= 0):
        raise ValueError(f"eval_every must be an integer >= 0, got {eval_every!r}")
    if not (is_int(eval_episodes) and eval_episodes > 0):
        raise ValueError(f"eval_episodes must be a positive integer, got {eval_episodes!r}")
    if not (isinstance(checkpoint_every_s, int | float) and checkpoint_every_s >= 0):
        raise ValueError(f"checkpoint_every_s must be >= 0, got {checkpoint_every_s!r}")

"""One run loop for every trainer: budget, held-out evaluation, the log row, checkpoint
cadence, interrupt and NaN handling, resume (PPO in ``stagrl.experiments.train``, MADDPG in
``stagrl.experiments.train_maddpg`` plug in with their collect and update only).

A run folder holds ``checkpoint.pt`` (atomic, every ``checkpoint_every_s`` and at the end),
``progress.csv`` (one row per iteration, :data:`COLUMNS`), ``config.json`` (every config,
the seed, versions) and ``tb/`` (TensorBoard, x-axis = env steps, hyper-parameters at the
end). ``iterations`` and ``minutes`` are totals over the run, counting time before a
resume, so rerunning an interrupted command with ``resume=True`` finishes the same run. A
NaN or an infinity in a loss or a parameter stops training with :class:`NonFiniteError`
(a ``ValueError``) and leaves the last good checkpoint; SIGINT and SIGTERM write the last
completed iteration and raise ``KeyboardInterrupt``.
"""

from __future__ import annotations

import copy
import csv
import math
import os
import random
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from stagrl import __version__
from stagrl.algorithms import get_algorithm
from stagrl.algorithms.ppo import NonFiniteError, PPOConfig, check_parameters
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.evaluate import EVAL_SEED, TEST_EPISODES, VALID_SEED, run_episodes
from stagrl.experiments.lifecycle import sigterm_as_interrupt
from stagrl.limits import check_memory, env_bytes, model_bytes
from stagrl.outputs import LOCK, lock_dir, prepare_dir
from stagrl.policies.learned import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    RUN_FIELDS,
    LearnedPolicy,
    check_fields,
    obs_layout,
    read_checkpoint,
)
from stagrl.utils import ConfigBase, atomic_write, doc_field, is_int, is_num

COLUMNS = (
    "iteration",
    "env_steps",
    "wall_s",
    "episode_return",
    "tcr",
    "art",
    "acr",
    "completion_rate",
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
    "eval/completion_rate",
    "loss/bc",
    "bc/agreement",
    "bc/teacher_fraction",
)
CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"  # RunConfig.keep_best
SELECT_ON = ("tcr", "completion_rate")  # RunConfig.select_on: evaluation metrics, higher wins
PROGRESS = "progress.csv"


@dataclass(frozen=True)
class RunConfig(ConfigBase):
    """The run settings every trainer shares (the algorithm's own config is separate)."""

    minutes: float | None = doc_field("wall-clock budget over the run (minutes)", default=None)
    iterations: int | None = doc_field("iteration budget over the whole run", default=None)
    seed: int = doc_field("training seed (models, sampling, episode seeds)", default=0)
    resume: bool = doc_field("continue the run in the output folder", default=False)
    progress: bool | str = doc_field(
        "True: a progress bar; 'lines': one line per iteration on stderr; False: quiet",
        default=True,
    )
    eval_every: int = doc_field("held-out evaluation every K iterations (0: never)", default=10)
    eval_episodes: int = doc_field("held-out episodes per evaluation", default=16)
    eval_seed: int = doc_field(
        "first episode seed of the evaluations (default: the first test episodes, as the "
        f"tables'; {VALID_SEED:,}: a validation range no table uses)",
        default=EVAL_SEED,
    )
    keep_best: bool = doc_field(
        f"also write {BEST}: the checkpoint of the evaluation with the highest select_on "
        "(model selection; needs a validation eval_seed, not the test episodes)",
        default=False,
    )
    select_on: str = doc_field(
        f"the evaluation metric keep_best maximises: one of {', '.join(SELECT_ON)} "
        "(completion_rate: completed/arrived, which deferring work cannot raise)",
        default="tcr",
    )
    eval_cells: tuple[tuple[int, float], ...] | None = doc_field(
        "evaluate on each (N, lambda) cell, eval_episodes each, and log (and select on) the "
        "mean over the cells (ours: validation of a generalist); default: the run's scenario",
        default=None,
    )
    checkpoint_every_s: float = doc_field("seconds between checkpoints on disk", default=300.0)
    agents_range: tuple[int, int] | None = doc_field(
        "generalist training (ours): each iteration draws N uniformly from [lo, hi]", default=None
    )
    rate_range: tuple[float, float] | None = doc_field(
        "generalist training (ours): each iteration draws lambda uniformly from [lo, hi]",
        default=None,
    )

    def __post_init__(self) -> None:
        _check_budget(self.minutes, self.iterations, self.seed, self.eval_every,
                      self.eval_episodes, self.checkpoint_every_s)  # fmt: skip
        self.need_bools("resume", "keep_best")
        self.need(
            self.select_on in SELECT_ON,
            f"select_on must be one of {', '.join(SELECT_ON)}, got {self.select_on!r}",
        )
        self.need(
            is_int(self.eval_seed) and self.eval_seed >= EVAL_SEED,
            f"eval_seed must be an integer >= {EVAL_SEED:,} (training uses the seeds below), "
            f"got {self.eval_seed!r}",
        )
        if self.keep_best:
            self.need(self.eval_every > 0, "keep_best needs evaluations (eval_every > 0)")
            self.need(
                not EVAL_SEED <= self.eval_seed < EVAL_SEED + TEST_EPISODES,
                f"keep_best selects on the evaluation episodes: give a validation eval_seed "
                f"outside the test episodes [{EVAL_SEED:,}, {EVAL_SEED + TEST_EPISODES:,}) "
                f"(e.g. {VALID_SEED:,})",
            )
        for name, kind in (("agents_range", int), ("rate_range", float)):
            value = getattr(self, name)
            if value is None:
                continue
            ok = len(value) == 2 and all(is_num(v) for v in value) and 0 < value[0] <= value[1]
            if kind is int:
                ok = ok and all(float(v).is_integer() for v in value)
            self.need(ok, f"{name} must be two numbers 0 < lo <= hi, got {value!r}")
        if self.eval_cells is not None:
            cells = self.eval_cells
            ok = isinstance(cells, tuple | list) and len(cells) > 0
            for cell in cells if ok else ():
                ok = ok and isinstance(cell, tuple | list) and len(cell) == 2
                ok = ok and all(is_num(v) for v in cell) and cell[0] >= 1 and cell[1] > 0
                ok = ok and float(cell[0]).is_integer()
            self.need(ok, f"eval_cells must be (N >= 1, lambda > 0) pairs, got {cells!r}")
        self.need(
            self.progress in (True, False, "lines"),
            f"progress must be True, False or 'lines', got {self.progress!r}",
        )


class Trainer(Protocol):
    """What an algorithm plugs into :func:`run`.

    ``trainer``: the ``AlgoSpec.trainer`` it serves; ``config``: (name, checkpoint key,
    class) of its own config. ``make_learner`` builds the learner (``actor``, ``nets``,
    ``state_dict``/``load_state_dict``); ``collect`` rolls out one iteration's episodes and
    returns ``(data, info["episode"], row extras)``; ``update`` learns from the data and
    returns the row's loss terms and diagnostics; ``after_save(snapshot, out, complete)``
    writes what goes beside the checkpoint (``complete``: the learner's data matches it);
    ``memory`` estimates the bytes its collect and update hold (``{what drives it: bytes}``,
    :mod:`stagrl.limits`), checked before anything is allocated or written."""

    trainer: str
    config: tuple[str, str, type]

    def make_learner(self, spec, scenario, cfg, actor_config, critic_config, seed, out, saved): ...
    def collect(self, env, learner, seeds, env_steps): ...
    def update(self, data, learner): ...
    def after_eval(self, learner) -> None: ...
    def after_save(self, snapshot, out, complete) -> None: ...
    def memory(self, scenario, cfg, actor_config, critic_config) -> dict[str, int]: ...


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    """Every random stream a run draws from: its generator, torch, numpy and Python's."""
    np_state = np.random.get_state()
    return {
        "generator": generator.get_state(),
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "python": random.getstate(),
    }


# ---------------------------------------------------------------------- the loop
# what a keep_best entry was chosen on (RunConfig fields; see selection)
SELECTION_KEYS = ("eval_seed", "eval_episodes", "eval_cells", "select_on")


def selection(rc: RunConfig) -> dict[str, Any]:
    """The validation a ``keep_best`` entry is selected on (``eval_cells`` only when given,
    ``select_on`` only when not TCR, so entries written before it existed still match)."""
    chosen: dict[str, Any] = {"eval_seed": rc.eval_seed, "eval_episodes": rc.eval_episodes}
    if rc.eval_cells:
        chosen["eval_cells"] = [[int(n), float(r)] for n, r in rc.eval_cells]
    if rc.select_on != "tcr":
        chosen["select_on"] = rc.select_on
    return chosen


def check_selection(best: dict[str, Any], rc: RunConfig) -> None:
    """Raises ValueError unless ``rc`` evaluates as the run's saved ``best`` was selected
    (the same eval_seed, eval_episodes, cells and select_on): a best value on other
    episodes, cells or metrics does not compare."""
    now, unset = selection(rc), {"select_on": "tcr"}  # what a missing entry means
    for key in SELECTION_KEYS:
        value, saved = now.get(key, unset.get(key)), best.get(key, unset.get(key))
        if saved != value:
            raise ValueError(
                f"--resume --keep-best: the run's best checkpoint was selected with {key} "
                f"{saved!r}, not {value!r}; resume with the run's evaluation settings"
            )


def run(
    plugin: Trainer,
    algo: str,
    scenario: ScenarioConfig | None,
    algo_config: Any,
    actor_config: Any,
    critic_config: Any,
    out_dir: str | os.PathLike[str],
    rc: RunConfig,
) -> dict[str, Any]:
    """Train ``algo`` with ``plugin`` until the budget of ``rc`` (none: until interrupted).
    Returns ``{"iteration", "env_steps", "wall_s", "checkpoint", "last": last CSV row}``."""
    # -- setup: resolve configs (from the checkpoint on resume), learner, log
    spec = get_algorithm(algo)
    if spec.trainer != plugin.trainer:
        raise ValueError(f"{algo} is trained with {spec.trainer}, not {plugin.trainer}")
    out = Path(out_dir)
    ckpt_path, csv_path = out / CHECKPOINT, out / PROGRESS
    saved, scenario, cfg, actor_config, critic_config = resolve_configs(
        out, rc.resume, algo, rc.seed, spec, scenario, algo_config, actor_config, critic_config,
        plugin.config,
    )  # fmt: skip
    ranges = {k: list(v) for k, v in (("agents", rc.agents_range), ("rate", rc.rate_range)) if v}
    if ranges and algo != "stagrl":
        raise ValueError(f"generalist ranges need a size-free model (stagrl), not {algo}")
    if saved is not None:  # resume: the run's ranges, unless others are given
        before = saved.get("ranges", {})
        if ranges and ranges != before:
            raise ValueError(f"--resume: the run was trained with ranges {before}, not {ranges}")
        ranges = before
        if rc.keep_best and saved.get("best") is not None:  # select on the same validation
            check_selection(saved["best"], rc)
    # -- bounds: refuse what cannot fit before any file or tensor is made
    largest = scenario.replace(  # a generalist's largest cell
        **({"num_agents": int(max(ranges["agents"]))} if "agents" in ranges else {}),
        **({"arrival_rate": float(max(ranges["rate"]))} if "rate" in ranges else {}),
    )
    eval_scenarios = [  # the evaluation cells (default: the run's scenario)
        scenario.replace(num_agents=int(n), arrival_rate=float(rate))
        for n, rate in rc.eval_cells or ()
    ] or [scenario]
    eval_largest = scenario.replace(  # the largest N and the largest lambda of the cells
        num_agents=max(c.num_agents for c in eval_scenarios),
        arrival_rate=max(c.arrival_rate for c in eval_scenarios),
    )
    check_memory(
        {
            "--num-envs, --agents, --rate or horizon": env_bytes(cfg.num_envs, largest),
            **plugin.memory(largest, cfg, actor_config, critic_config),
            "--actor/--critic sizes (hidden, layers, heads)": model_bytes(
                spec, actor_config, critic_config, largest, cfg.num_envs
            ),
            "--eval-episodes": env_bytes(rc.eval_episodes, eval_largest) if rc.eval_every else 0,
        },
        "this training run",
    )
    created = not out.exists()
    new_folder = created or not any(out.iterdir())
    prepare_dir(out, "--out")  # creates it; removes temps of an interrupted write
    lock = lock_dir(out, "--out")  # held to the end: a second writer of the folder is refused
    it, env_steps, wall_before = 0, 0, 0.0
    if saved is not None:
        it, env_steps, wall_before = saved["iteration"], saved["env_steps"], saved["wall_s"]
    configs = {
        "algo": algo,
        "seed": rc.seed,
        "scenario": scenario.to_dict(),
        plugin.config[1]: cfg.to_dict(),
        "actor_config": actor_config.to_dict(),
        "critic_config": critic_config.to_dict(),
    }
    if ranges:  # generalist: each iteration's cell is drawn from the ranges
        configs["ranges"] = ranges
    try:
        torch.manual_seed(rc.seed)
        learner = plugin.make_learner(
            spec, scenario, cfg, actor_config, critic_config, rc.seed, out, saved
        )
        log = RunLog(out, csv_path, it, env_steps, rc.resume)
        write_run_config(out, configs)
        env = SwarmEnv(scenario, num_envs=cfg.num_envs)
    except BaseException:
        if new_folder:
            _discard_new_run(out, created)
        lock.release()
        raise
    t_start = time.perf_counter()

    def wall() -> float:
        return wall_before + time.perf_counter() - t_start

    def save(snapshot: dict[str, Any], complete: bool) -> None:
        save_checkpoint(snapshot, ckpt_path)
        plugin.after_save(snapshot, out, complete)

    def over() -> bool:
        return (rc.iterations is not None and it >= rc.iterations) or (
            rc.minutes is not None and wall() >= 60.0 * rc.minutes
        )

    snapshot = checkpoint_payload(configs, learner, it, env_steps, wall())
    best = saved.get("best") if saved is not None else None  # keep_best: the best so far
    on_disk, last_save = it, time.perf_counter()
    complete = True  # the learner's data (MADDPG's replay) matches the snapshot
    row: dict[str, Any] = {}
    bar = tqdm(
        total=rc.iterations, initial=it, unit="it", desc=algo, disable=rc.progress is not True,
        dynamic_ncols=True,
    )  # fmt: skip
    restore = sigterm_as_interrupt()  # SIGTERM writes the last iteration too
    failed = finished = False
    try:
        while not over():
            check_parameters(learner.nets, f" before iteration {it + 1}")
            complete = False

            # -- collect: E episodes, the whole horizon
            t0 = time.perf_counter()
            seeds = train_seeds(rc.seed, it, cfg.num_envs)
            if ranges:
                env = SwarmEnv(draw_cell(scenario, ranges, rc.seed, it), num_envs=cfg.num_envs)
            data, episode, extras = plugin.collect(env, learner, seeds, env_steps)
            t1 = time.perf_counter()

            # -- update: the algorithm's own
            stats = plugin.update(data, learner)
            check_parameters(learner.nets, f" after iteration {it + 1}")
            t2 = time.perf_counter()
            it += 1
            env_steps += env.cfg.horizon * cfg.num_envs

            # -- evaluate: greedy actions on held-out seeds
            done = over()
            evaluation: dict[str, float] = {}
            per_cell: dict[str, float] = {}
            if rc.eval_every and (it % rc.eval_every == 0 or done):
                evaluation, per_cell = evaluate_cells(
                    learner.actor, eval_scenarios, rc.eval_episodes, rc.eval_seed
                )
                plugin.after_eval(learner)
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
                "time/rollout_s": t1 - t0,
                "time/update_s": t2 - t1,
                "time/eval_s": t3 - t2,
                **{f"eval/{k}": v for k, v in evaluation.items()},
                **per_cell,  # not in COLUMNS: TensorBoard only
                **extras,  # not in COLUMNS: TensorBoard only
            }
            log.write(row)
            bar.update(1)
            bar.set_postfix(tcr=f"{row['tcr']:.1f}", eval_tcr=log.last_eval, refresh=False)
            if rc.progress == "lines":
                print_progress(algo, row, log.last_eval, rc.iterations, rc.minutes, sys.stderr)

            # -- checkpoint: in memory every iteration, on disk every few minutes and at the end
            snapshot = checkpoint_payload(configs, learner, it, env_steps, wall())
            if rc.keep_best:  # model selection on the validation episodes
                key = f"eval_{rc.select_on}"
                if evaluation and (best is None or evaluation[rc.select_on] > best[key]):
                    best = {
                        "iteration": it, "env_steps": env_steps, key: evaluation[rc.select_on],
                        **selection(rc),
                    }  # fmt: skip
                    save_checkpoint({**snapshot, "best": best}, out / BEST)
                snapshot["best"] = best
            complete = True
            if done or time.perf_counter() - last_save >= rc.checkpoint_every_s:
                save(snapshot, True)
                on_disk, last_save = it, time.perf_counter()
        finished = True
    except NonFiniteError as exc:
        # the learner's data now holds the failed iteration's: only the checkpoint is written
        if snapshot["iteration"] > on_disk or not ckpt_path.exists():
            save(snapshot, False)
        raise NonFiniteError(
            f"training stopped: {exc}; last good checkpoint {ckpt_path} "
            f"(iteration {snapshot['iteration']})"
        ) from None
    except KeyboardInterrupt as exc:
        if snapshot["iteration"] > on_disk or not ckpt_path.exists():
            save(snapshot, complete)
        why = f" by {exc.args[0]}" if exc.args else ""
        print(
            f"stagrl: interrupted{why}: wrote {ckpt_path} (iteration {snapshot['iteration']});"
            " the same command with --resume continues the run",
            file=sys.stderr, flush=True,
        )  # fmt: skip
        raise
    except BaseException:
        failed = True
        raise
    finally:
        restore()
        bar.close()
        log.close(configs, row)
        if failed and new_folder and not ckpt_path.exists():
            # nothing half-written: a new run that made no checkpoint
            _discard_new_run(out, created)
        if not finished:  # leaving with an error: the lock goes now
            lock.release()
    try:
        if snapshot["iteration"] > on_disk or not ckpt_path.exists():
            save(snapshot, True)
    finally:
        lock.release()
    return {
        "iteration": it,
        "env_steps": env_steps,
        "wall_s": wall(),
        "checkpoint": str(ckpt_path),
        "last": row,
    }


def draw_cell(
    scenario: ScenarioConfig, ranges: dict[str, list[float]], seed: int, iteration: int
) -> ScenarioConfig:
    """Generalist training: iteration ``iteration``'s scenario, N and lambda drawn uniformly
    from ``ranges`` (``{"agents": [lo, hi], "rate": [lo, hi]}``) by a generator seeded with
    ``(seed, iteration)``, so a resumed run draws the same cells."""
    rng = np.random.default_rng([seed, iteration, 0x5EED])
    changes: dict[str, Any] = {}
    if "agents" in ranges:
        lo, hi = (int(v) for v in ranges["agents"])
        changes["num_agents"] = int(rng.integers(lo, hi + 1))
    if "rate" in ranges:
        lo, hi = ranges["rate"]
        changes["arrival_rate"] = round(float(rng.uniform(lo, hi)), 3)
    return scenario.replace(**changes)


def _discard_new_run(out: Path, created: bool) -> None:
    """Remove what a new run wrote before it failed (no checkpoint: nothing to resume)."""
    import shutil

    for name in (PROGRESS, "config.json", f".{PROGRESS}.tmp", LOCK):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "tb", ignore_errors=True)
    if created:
        try:
            out.rmdir()  # only if empty
        except OSError:
            pass


def train_seeds(seed: int, iteration: int, num_envs: int) -> list[int]:
    """Episode seeds of the ``iteration``-th iteration (0-based): all below ``EVAL_SEED``."""
    return [(seed * 10_000 + iteration * num_envs + e) % EVAL_SEED for e in range(num_envs)]


def evaluate_actor(
    actor: torch.nn.Module, scenario: ScenarioConfig, episodes: int, seed: int = EVAL_SEED
) -> dict[str, float]:
    """Greedy (argmax) episodes on seeds ``seed, seed + 1, ...``: mean tcr, art, acr,
    return and completion_rate."""
    from stagrl.models.stgga_scorer import STGGAScorer
    from stagrl.policies.auction_learned import LearnedAuctionPolicy

    if isinstance(actor, STGGAScorer):  # an edge scorer acts through its auction
        policy = LearnedAuctionPolicy(scenario, scorer=actor)
    else:
        policy = LearnedPolicy.from_actor(scenario, actor, deterministic=True)
    actor.eval()
    res = run_episodes(policy, scenario, episodes, seed, num_envs=episodes, progress=False)
    keys = ("tcr", "art", "acr", "return", "completion_rate")
    return {k: _nanmean(torch.from_numpy(res[k])) for k in keys}


def evaluate_cells(
    actor: torch.nn.Module, scenarios: Sequence[ScenarioConfig], episodes: int, seed: int
) -> tuple[dict[str, float], dict[str, float]]:
    """:func:`evaluate_actor` on each scenario (the same episode seeds): the mean over the
    scenarios of each metric, and with more than one, each one's TCR as
    ``eval_cell/tcr/nN-lL`` (TensorBoard)."""
    results = [evaluate_actor(actor, cell, episodes, seed) for cell in scenarios]
    if len(results) == 1:
        return results[0], {}
    mean = {k: float(np.nanmean([r[k] for r in results])) for k in results[0]}
    per_cell = {
        f"eval_cell/tcr/n{c.num_agents}-l{c.arrival_rate:g}": r["tcr"]
        for c, r in zip(scenarios, results, strict=True)
    }
    return mean, per_cell


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """``torch.save`` to a temporary file in the same folder, then an atomic rename: a
    crash never leaves a half-written checkpoint, and the old one stays until replaced."""
    return atomic_write(path, lambda fh: torch.save(payload, fh), binary=True)


def checkpoint_payload(
    configs: dict[str, Any], learner: Any, iteration: int, env_steps: int, wall_s: float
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


def set_rng(state: dict[str, Any], generator: torch.Generator) -> None:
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


def resolve_configs(
    out, resume, algo, seed, spec, scenario, algo_cfg, actor_config, critic_config,
    algo_config=("PPO config", "ppo", PPOConfig),
):  # fmt: skip
    """The run's checkpoint (``None`` for a new run) and its configs: taken from the
    checkpoint on resume (given ones must match), defaults otherwise, input widths
    calibrated for a new run of an algorithm that needs it.
    ``algo_config``: (name, checkpoint key, class) of the trainer's own config."""
    ckpt_path = out / CHECKPOINT
    saved: dict[str, Any] | None = None
    if resume:
        saved = read_checkpoint(ckpt_path, algo=algo)
        check_fields(saved, ckpt_path, {**RUN_FIELDS, algo_config[1]: dict})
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
        if given is not None and spec.calibrate is not None and key != algo_config[1]:
            # a width left unset (None) is calibrated by a new run: the checkpoint's holds
            unset = {k: v for k, v in stored.to_dict().items() if given.to_dict()[k] is None}
            given = kind.from_dict({**given.to_dict(), **unset})
        if given is not None and given.to_dict() != stored.to_dict():
            diff = [
                f"{k}={v!r} (checkpoint {stored.to_dict()[k]!r})"
                for k, v in given.to_dict().items()
                if stored.to_dict()[k] != v
            ]
            raise ValueError(f"checkpoint was trained with another {name}: {', '.join(diff)}")
        out.append(stored)
    return tuple(out)


class RunLog:
    """``progress.csv`` (appended on resume, rows past the checkpoint dropped) and
    TensorBoard when it is installed."""

    def __init__(
        self, out: Path, csv_path: Path, iteration: int, env_steps: int, resume: bool
    ) -> None:
        rows: list[dict[str, str]] = []
        if resume and csv_path.exists():
            with csv_path.open(newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if int(r["iteration"]) <= iteration]

        def write(fh) -> None:
            writer = csv.DictWriter(fh, COLUMNS, extrasaction="ignore", restval="")
            writer.writeheader()
            writer.writerows(rows)

        atomic_write(csv_path, write)  # a temp named with our pid (outputs.remove_stale_temps)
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
            # x-axis: env steps, so runs with different --num-envs line up
            self._tb = SummaryWriter(str(out / "tb"), purge_step=env_steps + 1)

    def write(self, row: dict[str, Any]) -> None:
        self._csv.writerow({k: _fmt(v) for k, v in row.items()})
        self._fh.flush()
        if "eval/tcr" in row:
            self.last_eval = f"{row['eval/tcr']:.1f}"
        if self._tb is not None:
            for key, value in row.items():
                if key != "env_steps" and isinstance(value, int | float) and math.isfinite(value):
                    self._tb.add_scalar(key, value, row["env_steps"])

    def close(self, configs: dict[str, Any], last: dict[str, Any]) -> None:
        """Close the CSV; TensorBoard gets the run's hyper-parameters beside its last metrics."""
        self._fh.close()
        if self._tb is not None:
            if last:
                hparams = {
                    f"{group}/{k}": v
                    for group in ("ppo", "maddpg", "actor_config", "critic_config", "scenario")
                    for k, v in configs.get(group, {}).items()
                    if isinstance(v, int | float | str | bool)
                }
                hparams["seed"] = configs["seed"]
                metrics = {
                    f"hparam/{k}": v
                    for k, v in last.items()
                    if k in ("tcr", "eval/tcr", "eval/acr", "episode_return")
                    and isinstance(v, int | float) and math.isfinite(v)
                }  # fmt: skip
                self._tb.add_hparams(hparams, metrics, run_name=".", global_step=last["env_steps"])
            self._tb.close()


def write_run_config(out: Path, configs: dict[str, Any]) -> Path:
    """``out/config.json``: every config of the run, its seed and the package versions."""
    import json

    payload = {
        **configs,
        "stagrl_version": __version__,
        "torch_version": str(torch.__version__),
        "python": sys.version.split()[0],
    }
    return atomic_write(out / "config.json", lambda fh: json.dump(payload, fh, indent=2))


def print_progress(
    algo: str, row: dict[str, Any], last_eval: str, iterations: int | None,
    minutes: float | None, file: Any = None,
) -> None:  # fmt: skip
    """One line per iteration (when stderr is not a terminal): iteration, env steps, wall
    time, the budget's ETA, train and last held-out TCR."""
    done = row["iteration"] / iterations if iterations else None
    if minutes:
        done = max(done or 0.0, row["wall_s"] / (60.0 * minutes))
    eta = f"{max(0.0, row['wall_s'] * (1 - done) / done / 60):.1f} min" if done else "?"
    print(
        f"{algo}: iteration {row['iteration']}, {row['env_steps']:,} env-steps, "
        f"{row['wall_s'] / 60:.1f} min, ETA {eta}; train TCR {row.get('tcr', math.nan):.1f}%, "
        f"eval TCR {last_eval}",
        file=file, flush=True,
    )  # fmt: skip


def _episode_means(episode: dict[str, torch.Tensor]) -> dict[str, float]:
    """Training-episode means for the CSV (``episode_return``: the team return)."""
    keys = {"episode_return": "return", "tcr": "tcr", "art": "art", "acr": "acr"}
    keys["completion_rate"] = "completion_rate"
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

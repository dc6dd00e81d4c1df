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

Where each part lives: ``run_config.py`` (:class:`RunConfig`, the training seeds, the
keep_best selection), ``run_state.py`` (checkpoints, random streams, the configs a resume
reads back), ``run_log.py`` (``progress.csv``, TensorBoard, progress lines); their names
are re-exported here.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from stagrl.algorithms import get_algorithm
from stagrl.algorithms.ppo import NonFiniteError, check_parameters
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.evaluate import EVAL_SEED, run_episodes
from stagrl.experiments.lifecycle import sigterm_as_interrupt
from stagrl.experiments.run_config import (  # noqa: F401  (re-exported)
    BEST,
    SELECT_ON,
    SELECTION_KEYS,
    RunConfig,
    _check_budget,
    check_selection,
    selection,
    train_seeds,
)
from stagrl.experiments.run_log import (  # noqa: F401  (re-exported)
    COLUMNS,
    PROGRESS,
    RunLog,
    _episode_means,
    _fmt,
    _nanmean,
    print_progress,
)
from stagrl.experiments.run_state import (  # noqa: F401  (re-exported)
    CHECKPOINT,
    _match_saved,
    checkpoint_payload,
    resolve_configs,
    rng_state,
    save_checkpoint,
    set_rng,
    write_run_config,
)
from stagrl.limits import check_memory, env_bytes, model_bytes
from stagrl.outputs import LOCK, lock_dir, prepare_dir
from stagrl.policies.learned import LearnedPolicy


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


# ---------------------------------------------------------------------- the loop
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
    saved, scenario, cfg, actor_config, critic_config = resolve_configs(
        out, rc.resume, algo, rc.seed, spec, scenario, algo_config, actor_config, critic_config,
        plugin.config,
    )  # fmt: skip
    ranges = _run_ranges(rc, algo, saved)
    # -- bounds: refuse what cannot fit before any file or tensor is made
    eval_scenarios = _check_bounds(
        plugin, spec, scenario, cfg, actor_config, critic_config, ranges, rc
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
        log = RunLog(out, out / PROGRESS, it, env_steps, rc.resume, rc.loggers)
        write_run_config(out, configs)
        log.start(configs)  # hyper-parameters at the start, not only at the end
        env = SwarmEnv(scenario, num_envs=cfg.num_envs)
    except BaseException:
        if new_folder:
            _discard_new_run(out, created)
        lock.release()
        raise
    loop = _Loop(
        plugin, algo, rc, out, configs, learner, log, env, cfg, scenario, ranges, eval_scenarios,
        (it, env_steps, wall_before), saved,
    )  # fmt: skip
    return loop.train(lock, new_folder, created)


def _run_ranges(rc: RunConfig, algo: str, saved: dict[str, Any] | None) -> dict[str, list]:
    """The run's generalist ranges (``{}``: one scenario): ``rc``'s, or on resume the run's
    own (given ones must match); a resumed keep_best must select on the same validation."""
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
    return ranges


def _check_bounds(
    plugin, spec, scenario, cfg, actor_config, critic_config, ranges, rc
) -> list[ScenarioConfig]:
    """Refuses a run whose largest cell (training or evaluation) cannot fit in memory;
    returns the evaluation scenarios (default: the run's scenario)."""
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
    return eval_scenarios


class _Loop:
    """The iterations of one :func:`run` call, from the first to the last save: the counters
    over the run (``it``, ``env_steps``, the wall time before a resume), the latest
    in-memory ``snapshot``, the ``best`` evaluation so far (keep_best) and the iteration
    ``on_disk``."""

    def __init__(
        self, plugin, algo, rc, out, configs, learner, log, env, cfg, scenario, ranges,
        eval_scenarios, counters, saved,
    ) -> None:  # fmt: skip
        self.plugin, self.algo, self.rc, self.out = plugin, algo, rc, out
        self.configs, self.learner, self.log, self.env = configs, learner, log, env
        self.cfg, self.scenario, self.ranges = cfg, scenario, ranges
        self.eval_scenarios = eval_scenarios
        self.it, self.env_steps, self.wall_before = counters
        self.ckpt_path = out / CHECKPOINT
        self.t_start = time.perf_counter()
        self.snapshot = checkpoint_payload(configs, learner, self.it, self.env_steps, self.wall())
        self.best = saved.get("best") if saved is not None else None  # keep_best: best so far
        self.on_disk, self.last_save = self.it, time.perf_counter()
        self.complete = True  # the learner's data (MADDPG's replay) matches the snapshot
        self.row: dict[str, Any] = {}

    def wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.t_start

    def over(self) -> bool:
        rc = self.rc
        return (rc.iterations is not None and self.it >= rc.iterations) or (
            rc.minutes is not None and self.wall() >= 60.0 * rc.minutes
        )

    def save(self, snapshot: dict[str, Any], complete: bool) -> None:
        save_checkpoint(snapshot, self.ckpt_path)
        self.plugin.after_save(snapshot, self.out, complete)

    def train(self, lock, new_folder: bool, created: bool) -> dict[str, Any]:
        """Iterates until the budget is spent; on a NaN, an interrupt or an error writes
        what can be resumed (a new run that wrote no checkpoint leaves nothing) and lets
        the exception through."""
        rc, ckpt_path = self.rc, self.ckpt_path
        bar = tqdm(
            total=rc.iterations, initial=self.it, unit="it", desc=self.algo,
            disable=rc.progress is not True, dynamic_ncols=True,
        )  # fmt: skip
        restore = sigterm_as_interrupt()  # SIGTERM writes the last iteration too
        failed = finished = False
        try:
            while not self.over():
                self.iteration(bar)
            finished = True
        except NonFiniteError as exc:
            # the learner's data now holds the failed iteration's: only the checkpoint is written
            if self.snapshot["iteration"] > self.on_disk or not ckpt_path.exists():
                self.save(self.snapshot, False)
            raise NonFiniteError(
                f"training stopped: {exc}; last good checkpoint {ckpt_path} "
                f"(iteration {self.snapshot['iteration']})"
            ) from None
        except KeyboardInterrupt as exc:
            if self.snapshot["iteration"] > self.on_disk or not ckpt_path.exists():
                self.save(self.snapshot, self.complete)
            why = f" by {exc.args[0]}" if exc.args else ""
            print(
                f"stagrl: interrupted{why}: wrote {ckpt_path} (iteration "
                f"{self.snapshot['iteration']}); the same command with --resume continues the run",
                file=sys.stderr, flush=True,
            )  # fmt: skip
            raise
        except BaseException:
            failed = True
            raise
        finally:
            restore()
            bar.close()
            self.log.close(self.configs, self.row)
            if failed and new_folder and not ckpt_path.exists():
                # nothing half-written: a new run that made no checkpoint
                _discard_new_run(self.out, created)
            if not finished:  # leaving with an error: the lock goes now
                lock.release()
        try:
            if self.snapshot["iteration"] > self.on_disk or not ckpt_path.exists():
                self.save(self.snapshot, True)
        finally:
            lock.release()
        return {
            "iteration": self.it,
            "env_steps": self.env_steps,
            "wall_s": self.wall(),
            "checkpoint": str(ckpt_path),
            "last": self.row,
        }

    def iteration(self, bar) -> None:
        """One iteration: collect, update, evaluate, log, checkpoint."""
        rc, cfg, plugin, learner = self.rc, self.cfg, self.plugin, self.learner
        check_parameters(learner.nets, f" before iteration {self.it + 1}")
        self.complete = False

        # -- collect: E episodes, the whole horizon
        t0 = time.perf_counter()
        seeds = train_seeds(rc.seed, self.it, cfg.num_envs)
        if self.ranges:
            cell = draw_cell(self.scenario, self.ranges, rc.seed, self.it)
            self.env = SwarmEnv(cell, num_envs=cfg.num_envs)
        data, episode, extras = plugin.collect(self.env, learner, seeds, self.env_steps)
        t1 = time.perf_counter()

        # -- update: the algorithm's own
        stats = plugin.update(data, learner)
        check_parameters(learner.nets, f" after iteration {self.it + 1}")
        t2 = time.perf_counter()
        self.it += 1
        self.env_steps += self.env.cfg.horizon * cfg.num_envs

        # -- evaluate: greedy actions on held-out seeds
        done = self.over()
        evaluation: dict[str, float] = {}
        per_cell: dict[str, float] = {}
        if rc.eval_every and (self.it % rc.eval_every == 0 or done):
            evaluation, per_cell = evaluate_cells(
                learner.actor, self.eval_scenarios, rc.eval_episodes, rc.eval_seed
            )
            plugin.after_eval(learner)
        t3 = time.perf_counter()

        # -- log
        self.row = row = {
            "iteration": self.it,
            "env_steps": self.env_steps,
            "wall_s": round(self.wall(), 2),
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
        self.log.write(row)
        bar.update(1)
        bar.set_postfix(tcr=f"{row['tcr']:.1f}", eval_tcr=self.log.last_eval, refresh=False)
        if rc.progress == "lines":
            print_progress(
                self.algo, row, self.log.last_eval, rc.iterations, rc.minutes, sys.stderr
            )
        self.checkpoint(evaluation, done)

    def checkpoint(self, evaluation: dict[str, float], done: bool) -> None:
        """In memory every iteration, on disk every few minutes and at the end; with
        keep_best, the best evaluation's checkpoint too."""
        rc = self.rc
        snapshot = self.snapshot = checkpoint_payload(
            self.configs, self.learner, self.it, self.env_steps, self.wall()
        )
        if rc.keep_best:  # model selection on the validation episodes
            key = f"eval_{rc.select_on}"
            best = self.best
            if evaluation and (best is None or evaluation[rc.select_on] > best[key]):
                best = self.best = {
                    "iteration": self.it, "env_steps": self.env_steps,
                    key: evaluation[rc.select_on], **selection(rc),
                }  # fmt: skip
                save_checkpoint({**snapshot, "best": best}, self.out / BEST)
            snapshot["best"] = best
        self.complete = True
        if done or time.perf_counter() - self.last_save >= rc.checkpoint_every_s:
            self.save(snapshot, True)
            self.on_disk, self.last_save = self.it, time.perf_counter()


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


def pop_counters(module: torch.nn.Module) -> dict[str, float]:
    """The module's counters since the last call (``pop_counters()``, e.g. the MLP actor's
    zero-padding drops); ``{}`` for modules without any."""
    pop = getattr(module, "pop_counters", None)
    return pop() if callable(pop) else {}

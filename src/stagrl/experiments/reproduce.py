"""``stagrl reproduce``: the paper's Tables 2-4 and Figures 1-2 in one command.

A sweep is a set of *cells*: one allocator on one scenario (N, lambda) over the episodes
``seed .. seed + episodes - 1`` (``seed`` defaults to :data:`EVAL_SEED`, above every training
seed). A cell is split into *shards* of ``shard_size`` consecutive seeds; shards run in
this process, in a local process pool (``workers``) or as Ray tasks (``ray_address``), and
a cell's per-episode metrics are the shards' concatenated in seed order. Episodes are pure
functions of their seeds and policies are reset per shard with the shard's seeds, so the
numbers do not depend on where or how a cell was split.

Outputs under ``out`` (default ``results/``):

- ``<table>/cells/<key>.json``: one finished cell (spec, per-episode metrics, summary),
  written atomically; a rerun skips cells whose file has the same spec (scenario, seeds,
  episodes, policy options, checkpoint sha256), so an interrupted sweep resumes.
- ``<table>.csv`` (one row per cell) and ``<table>.md`` (ours beside the paper's numbers,
  ``stagrl/data/paper_results.json``), for table2, table3 and table4.
- ``fig1.png`` (training return curves), ``fig2.png`` + ``fig2.csv`` (attention trace).
- ``manifest.json``: seeds, episodes, checkpoints' sha256, versions, wall times, notices.

Allocators that cannot be built (no checkpoint yet, not registered) are rows marked
"not available: <reason>" in the markdown and left out of the CSV; an explicitly given
path (``checkpoint``, ``checkpoint_dir``) that does not exist is a ``ValueError``.
"""

from __future__ import annotations

import csv
import datetime
import hashlib
import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.env.metrics import summarize
from stagrl.env.tasks import EXPIRED
from stagrl.experiments.evaluate import (
    EVAL_SEED,
    _jsonable,
    paper_numbers,
    paper_results,
    run_episodes,
    write_json,
)
from stagrl.experiments.lifecycle import die_with_parent, sigterm_as_interrupt
from stagrl.outputs import remove_stale_temps
from stagrl.policies import POLICIES, make_policy
from stagrl.policies.learned import DEFAULT_CHECKPOINT, read_checkpoint, repo_root
from stagrl.utils import atomic_write

TARGETS = ("table2", "table3", "table4", "fig1", "fig2")
TABLES = ("table2", "table3", "table4")
DEFAULT_EPISODES = 500  # per cell, as in the paper
QUICK_EPISODES = 4
DEFAULT_SHARD = 250
OFFLINE_EPISODES = 100  # per cell for the OR-Tools planners (seconds per episode)

# Tables 2 and 3 rows: our registry name and the paper's label (None: not in the paper)
ALLOCATORS: tuple[tuple[str, str | None], ...] = (
    ("hungarian", "HA"),
    ("greedy", "GD"),
    ("maddpg", "MADDPG"),
    ("mappo", "MAPPO"),
    ("stagrl", "STA-GRL"),
    ("greedy-intent", None),
    ("greedy-eta", None),
    ("hungarian-dl", None),
    ("hungarian-eta", None),
    ("cbba", None),
    ("rolling-vrptw", None),
    ("clairvoyant", None),
)
TABLE2_AGENTS, TABLE2_RATES = 30, (0.4, 0.6, 0.8, 1.0)  # Table 2 (+ section 4.4's 1.0)
TABLE3_AGENTS, TABLE3_RATE = (20, 30, 40, 50, 60), 0.8  # Table 3
TABLE4_AGENTS, TABLE4_RATE = 30, 0.6  # Table 4
FIG1_ALGOS = (("maddpg", "MADDPG"), ("mappo", "MAPPO"), ("stagrl", "STA-GRL"))  # Figure 1
FIG2_AGENTS, FIG2_RATE, FIG2_WINDOW = 30, 0.6, 60  # Figure 2
METRICS = ("tcr", "art", "acr", "latency", "conflict_steps")
HEADERS = {
    "tcr": "TCR (%)",
    "art": "ART (s)",
    "acr": "ACR (%)",
    "latency": "latency (s)",
    "conflict_steps": "conflict steps (%)",
}
PAPER = ("tcr", "art", "acr")
# relative cost per episode-agent, for scheduling the slow shards first
_COST = {
    "stagrl": 6.0,
    "mappo": 4.0,
    "maddpg": 4.0,
    "cbba": 5.0,
    "clairvoyant": 3.0,
    "rolling-vrptw": 8.0,
}
# scenario options that only add an observation key: left out of a cell's spec while off,
# so cells cached before the option existed stay valid (they change no metric)
_OBSERVATION_ONLY = ("service_intent",)


# ---------------------------------------------------------------------- small helpers
def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split())


def _display(path: str | Path | None) -> str | None:
    """A path relative to the repository root when it is inside it."""
    if path is None:
        return None
    p = Path(path).resolve()
    try:
        return str(p.relative_to(repo_root().resolve()))
    except ValueError:
        return str(p)


def _fmt(summary: Mapping[str, float] | None) -> str:
    if summary is None or summary["mean"] is None or not math.isfinite(summary["mean"]):
        return "—"
    text = f"{summary['mean']:.1f}"
    ci = summary.get("ci95")
    if ci is not None and math.isfinite(ci):
        text += f" ± {ci:.2f}"
    return text


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    return [line(header), "| " + " | ".join("-" * w for w in widths) + " |", *map(line, rows)]


# ---------------------------------------------------------------------- the plan
@dataclass
class Cell:
    """One allocator on one scenario over ``episodes`` seeds from ``seed``."""

    key: str
    policy: str
    config: ScenarioConfig
    kwargs: dict[str, Any]
    episodes: int
    seed: int
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None

    def spec(self) -> dict[str, Any]:
        """What a cell file must match to be reused (the checkpoint by hash, not path)."""
        opts = {k: v for k, v in self.kwargs.items() if k != "checkpoint"}
        config = self.config.to_dict()
        for key in _OBSERVATION_ONLY:
            if not config.get(key, True):
                del config[key]
        return {
            "policy": self.policy,
            "config": config,
            "seed": self.seed,
            "episodes": self.episodes,
            "options": opts,
            "checkpoint_sha256": self.checkpoint_sha256,
        }

    def ident(self) -> str:
        return json.dumps(self.spec(), sort_keys=True)


@dataclass
class Row:
    """A table row: a cell to run, or the reason it cannot run."""

    name: str  # registry name (table 2/3) or ablation variant (table 4)
    label: str
    config: ScenarioConfig
    cell: Cell | None = None
    reason: str | None = None
    result: dict[str, Any] | None = None  # filled after the sweep
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Setup:
    kwargs: dict[str, Any]
    checkpoint: str | None
    sha: str | None
    reason: str | None


class _Planner:
    """Builds each (policy, options) once to check it and hash its checkpoint."""

    def __init__(
        self, episodes: int, seed: int, notices: list[str], offline_episodes: int | None = None
    ) -> None:
        self.episodes, self.seed, self.notices = episodes, seed, notices
        self.offline_episodes = episodes if offline_episodes is None else offline_episodes
        self._cache: dict[str, _Setup] = {}
        self._noticed: set[str] = set()

    def setup(self, name: str, config: ScenarioConfig, kwargs: dict[str, Any]) -> _Setup:
        ident = json.dumps([name, kwargs], sort_keys=True)
        if ident in self._cache:
            return self._cache[ident]
        reason = checkpoint = sha = None
        if name not in POLICIES:
            reason = f"{name!r} is not in this version's policy registry"
        else:
            try:
                policy = make_policy(name, config, **kwargs)
                path = getattr(policy, "checkpoint", None)
                if path is not None and Path(path).is_file():
                    checkpoint, sha = str(Path(path).resolve()), sha256_file(path)
            except ValueError as exc:
                reason = _one_line(exc)
        kw = dict(kwargs)
        if checkpoint is not None:
            kw["checkpoint"] = checkpoint
        out = self._cache[ident] = _Setup(kw, checkpoint, sha, reason)
        return out

    def row(
        self, key: str, name: str, label: str, config: ScenarioConfig, kwargs: dict[str, Any]
    ) -> Row:
        s = self.setup(name, config, kwargs)
        row = Row(name=name, label=label, config=config)
        if s.reason is not None:
            row.reason = s.reason
            if s.reason not in self._noticed:
                self._noticed.add(s.reason)
                self.notices.append(f"{label}: not available: {s.reason}")
            return row
        # a planner (seconds per episode) runs on the first offline_episodes only
        episodes = self.episodes
        if POLICIES[name].slow:
            episodes = min(episodes, self.offline_episodes)
        row.cell = Cell(key, name, config, s.kwargs, episodes, self.seed, s.checkpoint, s.sha)
        return row


def _learned_kwargs(name: str, checkpoint: Path) -> dict[str, Any]:
    """The STA-GRL rows use ``checkpoint``; other learned policies their own default."""
    if name == "stagrl":
        return {"checkpoint": str(checkpoint), "deterministic": True}
    if name in POLICIES and POLICIES[name].learned:
        return {"deterministic": True}
    if name in POLICIES and POLICIES[name].offline:
        return {"workers": 1, "progress": False}  # the sweep's own workers parallelise
    return {}


def _label(name: str, paper_label: str | None) -> str:
    return f"{paper_label} ({name})" if paper_label else name


def _allocators(policies: Sequence[str] | None) -> list[tuple[str, str | None]]:
    if policies is None:
        return list(ALLOCATORS)
    known = dict(ALLOCATORS)
    return [(n, known.get(n)) for n in dict.fromkeys(policies)]


def plan_table2(p: _Planner, ckpt: Path, policies: Sequence[str] | None) -> list[Row]:
    rows = []
    for rate in TABLE2_RATES:
        cfg = ScenarioConfig(num_agents=TABLE2_AGENTS, arrival_rate=rate)
        for name, paper_label in _allocators(policies):
            key = f"{name}-n{TABLE2_AGENTS}-l{rate:g}"
            rows.append(
                p.row(key, name, _label(name, paper_label), cfg, _learned_kwargs(name, ckpt))
            )
    return rows


def plan_table3(p: _Planner, ckpt: Path, policies: Sequence[str] | None) -> list[Row]:
    rows = []
    for n in TABLE3_AGENTS:
        cfg = ScenarioConfig(num_agents=n, arrival_rate=TABLE3_RATE)
        for name, paper_label in _allocators(policies):
            key = f"{name}-n{n}-l{TABLE3_RATE:g}"
            rows.append(
                p.row(key, name, _label(name, paper_label), cfg, _learned_kwargs(name, ckpt))
            )
    return rows


def ablation_checkpoint(ckpt_dir: Path, ablation: str) -> Path:
    return ckpt_dir / f"stagrl-{ablation}-n{TABLE4_AGENTS}-l{TABLE4_RATE:g}.pt"


def _check_ablation(path: Path, ablation: str) -> str | None:
    """Why ``path`` is not a checkpoint of ``ablation`` (None when it is)."""
    from stagrl.experiments.train import ABLATIONS

    if not path.is_file():
        return (
            f"no checkpoint {_display(path)} (train it with `stagrl train stagrl --ablation "
            f"{ablation} --agents {TABLE4_AGENTS} --rate {TABLE4_RATE:g}`)"
        )
    try:
        data = read_checkpoint(path, algo="stagrl")
    except ValueError as exc:
        return _one_line(exc)
    which, changes = ABLATIONS[ablation]
    stored = data.get(f"{which}_config") or {}
    wrong = {k: stored.get(k) for k, v in changes.items() if stored.get(k) != v}
    if wrong:
        return f"checkpoint {_display(path)} is not the {ablation} ablation ({which} {wrong})"
    return None


def plan_table4(p: _Planner, ckpt: Path, ckpt_dir: Path) -> list[Row]:
    from stagrl.experiments.train import ABLATIONS

    cfg = ScenarioConfig(num_agents=TABLE4_AGENTS, arrival_rate=TABLE4_RATE)
    paper = paper_results()["table4"]
    by_ablation = {v: k for k, v in paper.get("ablation_names", {}).items()}
    paper_rows = {r["variant"]: r for r in paper["rows"]}
    rows = []
    for variant in ("full", *ABLATIONS):
        paper_row = paper_rows.get("full" if variant == "full" else by_ablation.get(variant, ""))
        desc = paper_row["description"] if paper_row else f"{variant} (ours, not in the paper)"
        if variant == "full":
            # the full model trained with the ablations' budget, when shipped apart
            same_budget = ckpt_dir / f"stagrl-full-n{TABLE4_AGENTS}-l{TABLE4_RATE:g}.pt"
            full = same_budget if same_budget.is_file() else ckpt
            row = p.row(full.stem, "stagrl", "full", cfg, _learned_kwargs("stagrl", full))
        else:
            path = ablation_checkpoint(ckpt_dir, variant)
            reason = _check_ablation(path, variant)
            if reason is None:
                kwargs = {"checkpoint": str(path), "deterministic": True}
                row = p.row(f"stagrl-{variant}-n30-l0.6", "stagrl", variant, cfg, kwargs)
            else:
                row = Row(name="stagrl", label=variant, config=cfg, reason=reason)
                p.notices.append(f"table4 {variant}: not available: {reason}")
        row.name = variant
        row.extra = {"description": desc, "paper": paper_row}
        rows.append(row)
    return rows


# ---------------------------------------------------------------------- running shards
def _materialize(path: str | None, sha: str | None, blob: bytes | None) -> str | None:
    """The checkpoint on this worker: ``path`` if it holds ``sha``, else ``blob`` written to
    a temporary file (a Ray worker on another machine has no copy of the repository's)."""
    if path is None or (Path(path).is_file() and (sha is None or sha256_file(path) == sha)):
        return path
    if blob is None:
        raise ValueError(f"checkpoint {path} is not on this worker and was not shipped")
    target = Path(tempfile.gettempdir()) / f"stagrl-checkpoint-{sha[:16]}.pt"
    if not (target.is_file() and sha256_file(target) == sha):
        atomic_write(target, lambda fh: fh.write(blob), binary=True)
    return str(target)


def run_shard(
    policy: str,
    config: dict[str, Any],
    kwargs: dict[str, Any],
    seed: int,
    episodes: int,
    threads: int = 1,
    checkpoint_sha: str | None = None,
    blob: bytes | None = None,
) -> tuple[dict[str, np.ndarray], float, float]:
    """Episodes ``seed .. seed + episodes - 1`` of one cell, as one batch: per-episode
    metrics, wall time and CPU time (s) of this process. Module-level, so process pools
    and Ray can run it by reference."""
    torch.set_num_threads(threads)
    t0, c0 = time.perf_counter(), time.process_time()
    kw = dict(kwargs)
    if "checkpoint" in kw:
        kw["checkpoint"] = _materialize(kw["checkpoint"], checkpoint_sha, blob)
    cfg = ScenarioConfig.from_dict(config)
    pol = make_policy(policy, cfg, **kw)
    out = run_episodes(pol, cfg, episodes, seed, num_envs=episodes, progress=False)
    return out, time.perf_counter() - t0, time.process_time() - c0


@dataclass
class _Shard:
    cell: int  # index into the unique cells
    start: int  # first episode offset within the cell
    count: int
    cost: float


def _shards(cells: Sequence[Cell], shard_size: int) -> list[_Shard]:
    out = []
    for i, c in enumerate(cells):
        weight = _COST.get(c.policy, 1.0) * c.config.num_agents * (0.5 + c.config.arrival_rate)
        for start in range(0, c.episodes, shard_size):
            count = min(shard_size, c.episodes - start)
            out.append(_Shard(i, start, count, weight * count))
    # slowest first: greedy list scheduling then keeps the workers evenly busy
    return sorted(out, key=lambda s: -s.cost)


def _shard_args(c: Cell, s: _Shard, threads: int) -> tuple:
    return (
        c.policy,
        c.config.to_dict(),
        c.kwargs,
        c.seed + s.start,
        s.count,
        threads,
        c.checkpoint_sha256,
    )


def _run_inline(cells, shards, threads, done) -> None:
    for s in shards:
        done(s, run_shard(*_shard_args(cells[s.cell], s, threads)))


def _init_worker(threads: int, parent: int) -> None:
    die_with_parent(parent)  # also when the parent is killed with SIGKILL
    torch.set_num_threads(threads)


def _run_pool(cells, shards, threads, done, workers: int) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")  # no fork of a parent holding torch/OpenMP threads
    pool = ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker, initargs=(threads, os.getpid())
    )
    try:
        futures = {
            pool.submit(run_shard, *_shard_args(cells[s.cell], s, threads)): s for s in shards
        }
        for fut in as_completed(futures):
            done(futures[fut], fut.result())
    except BaseException:
        # interrupted: stop the running shards now (finished cells are already on disk)
        procs = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        raise
    pool.shutdown()


def import_ray():
    """The ``ray`` module, or a one-line ``ValueError`` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise ValueError(
            "--ray needs Ray, which is not installed: pip install 'stagrl[ray]'"
        ) from exc
    return ray


def _run_ray(cells, shards, threads, done, address: str) -> None:
    ray = import_ray()
    started = False
    pending: dict[Any, _Shard] = {}
    if not ray.is_initialized():
        try:
            ray.init(address=None if address == "auto" else address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ValueError(f"cannot start or reach Ray at {address!r}: {_one_line(exc)}") from exc
        started = True
    try:
        # a worker that dies (OOM, lost node) is rerun by Ray up to max_retries times
        remote = ray.remote(max_retries=3, num_cpus=1)(run_shard)
        blobs: dict[str, Any] = {}
        for s in shards:
            c = cells[s.cell]
            blob = None
            if c.checkpoint is not None:
                if c.checkpoint_sha256 not in blobs:
                    blobs[c.checkpoint_sha256] = ray.put(Path(c.checkpoint).read_bytes())
                blob = blobs[c.checkpoint_sha256]
            pending[remote.remote(*_shard_args(c, s, threads), blob)] = s
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                done(pending.pop(ref), ray.get(ref))
    except BaseException:
        for ref in list(pending):
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------- cell files
def cell_path(out: Path, table: str, key: str) -> Path:
    return out / table / "cells" / f"{key}.json"


def _load_cell(path: Path, spec: Mapping[str, Any]) -> dict[str, Any] | None:
    """A finished cell with this spec, or None (absent, corrupt or another spec)."""
    try:
        data = json.loads(path.read_text("utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("spec") != _jsonable(spec):
        return None
    try:
        per = {k: np.array(v, dtype=np.float64) for k, v in data["per_episode"].items()}
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    if any(len(v) != spec["episodes"] for v in per.values()):
        return None
    return {"per_episode": per, "seconds": data.get("seconds"), "resumed": True}


def _cell_payload(cell: Cell, per: Mapping[str, np.ndarray], seconds: float) -> dict:
    from stagrl import __version__

    return _jsonable(
        {
            "spec": cell.spec(),
            "key": cell.key,
            "checkpoint": _display(cell.checkpoint),
            "stagrl_version": __version__,
            "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "seconds": seconds,
            "summary": summarize(dict(per)),
            "per_episode": dict(per),
        }
    )


def run_cells(
    tables: Mapping[str, Sequence[Row]],
    out: Path,
    shard_size: int,
    workers: int = 1,
    ray_address: str | None = None,
    threads: int = 1,
    progress: bool | str = False,
) -> dict[str, Any]:
    """Evaluate every cell of ``tables`` not already written under ``out`` and attach the
    results to the rows. Returns sweep statistics for the manifest. ``progress``: True, a
    bar; ``"lines"``, one line per finished cell on stderr (for logs); False, quiet."""
    for table in tables:  # temps of cells being written when a run was killed
        remove_stale_temps(out / table / "cells")
    unique: dict[str, Cell] = {}
    where: dict[str, list[tuple[str, Row]]] = {}
    for table, rows in tables.items():
        for row in rows:
            if row.cell is not None:
                ident = row.cell.ident()
                unique.setdefault(ident, row.cell)
                where.setdefault(ident, []).append((table, row))
    results: dict[str, dict[str, Any]] = {}
    for ident, cell in unique.items():
        for table, row in where[ident]:
            found = _load_cell(cell_path(out, table, row.cell.key), cell.spec())
            if found is not None:
                results[ident] = found
                break
    todo = [c for i, c in unique.items() if i not in results]
    idents = [c.ident() for c in todo]
    shards = _shards(todo, shard_size)
    parts: dict[int, dict[int, tuple[dict[str, np.ndarray], float, float]]] = {}
    expected = {i: len(range(0, c.episodes, shard_size)) for i, c in enumerate(todo)}
    cpu: dict[int, float] = {}
    bar = tqdm(
        total=sum(c.episodes for c in todo),
        desc="reproduce",
        unit="episode",
        disable=progress is not True,
        dynamic_ncols=True,
    )
    total_eps, done_eps, t_start = sum(c.episodes for c in todo), [0], time.perf_counter()

    def write(ident: str, payload: dict) -> None:
        for table, row in where[ident]:
            path = cell_path(out, table, row.cell.key)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_json(path, payload)

    def done(s: _Shard, result: tuple[dict[str, np.ndarray], float, float]) -> None:
        bar.update(s.count)
        got = parts.setdefault(s.cell, {})
        got[s.start] = result
        cell = todo[s.cell]
        if len(got) < expected[s.cell]:
            return
        ordered = [got[k] for k in sorted(got)]
        per = {k: np.concatenate([p[0][k] for p in ordered]) for k in ordered[0][0]}
        seconds = float(sum(p[1] for p in ordered))
        cpu[s.cell] = float(sum(p[2] for p in ordered))
        write(idents[s.cell], _cell_payload(cell, per, seconds))  # atomic, per cell
        results[idents[s.cell]] = {"per_episode": per, "seconds": seconds, "resumed": False}
        del parts[s.cell]
        done_eps[0] += cell.episodes
        if progress == "lines":
            elapsed = time.perf_counter() - t_start
            eta = elapsed * (total_eps - done_eps[0]) / done_eps[0]
            tcr = per.get("tcr", np.array([np.nan]))
            mean = float(np.nanmean(tcr)) if np.isfinite(tcr).any() else float("nan")
            print(
                f"reproduce: cell {cell.key} done ({len(results)}/{len(unique)} cells, "
                f"{done_eps[0]}/{total_eps} episodes computed), {elapsed / 60:.1f} min, ETA "
                f"{eta / 60:.1f} min; TCR {mean:.1f}%",
                file=sys.stderr, flush=True,
            )  # fmt: skip

    t0 = time.perf_counter()
    with bar:
        if not shards:
            pass
        elif ray_address is not None:
            _run_ray(todo, shards, threads, done, ray_address)
        elif workers > 1 and len(shards) > 1:
            _run_pool(todo, shards, threads, done, workers)
        else:
            _run_inline(todo, shards, threads, done)
    # cells found on disk for one table are copied to the others that need them
    for ident in unique:
        for table, row in where[ident]:
            path = cell_path(out, table, row.cell.key)
            if results[ident]["resumed"] and _load_cell(path, row.cell.spec()) is None:
                r = results[ident]
                write(ident, _cell_payload(row.cell, r["per_episode"], r["seconds"] or 0.0))
            row.result = {**results[ident], "summary": summarize(results[ident]["per_episode"])}
    return {
        "cells": len(unique),
        "computed": len(todo),
        "resumed": len(unique) - len(todo),
        "shards": len(shards),
        "episodes_computed": sum(c.episodes for c in todo),
        "wall_s": round(time.perf_counter() - t0, 2),
        "shard_wall_s": round(
            sum(r["seconds"] or 0.0 for i, r in results.items() if i in idents), 2
        ),
        "shard_cpu_s": round(sum(cpu.values()), 2),
    }


# ---------------------------------------------------------------------- writing tables
def _csv_rows(rows: Iterable[Row], table: str) -> tuple[list[str], list[list[Any]]]:
    head = [
        "table",
        "row",
        "policy",
        "paper_label",
        "num_agents",
        "arrival_rate",
        "episodes",
        "seed_first",
        "seed_last",
    ]
    for m in METRICS:
        head += [m, f"{m}_ci95", f"{m}_n"]
    head += [f"paper_{m}" for m in PAPER] + ["checkpoint", "checkpoint_sha256", "seconds"]
    body = []
    for row in rows:
        if row.cell is None or row.result is None:
            continue  # not available: only in the markdown
        c, s = row.cell, row.result["summary"]
        paper = _paper(table, row)
        line: list[Any] = [
            table,
            row.name,
            c.policy,
            _paper_label(row),
            c.config.num_agents,
            c.config.arrival_rate,
            c.episodes,
            c.seed,
            c.seed + c.episodes - 1,
        ]
        for m in METRICS:
            v = s.get(m, {"mean": math.nan, "ci95": math.nan, "n": 0})
            line += [_num(v["mean"]), _num(v["ci95"]), v["n"]]
        line += [_num(paper.get(m)) for m in PAPER]
        seconds = row.result.get("seconds")
        line += [
            _display(c.checkpoint) or "",
            c.checkpoint_sha256 or "",
            "" if seconds is None else f"{seconds:.2f}",
        ]
        body.append(line)
    return head, body


def _num(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return ""
    return repr(float(x))


def _paper_label(row: Row) -> str:
    return row.label.split(" (")[0] if " (" in row.label else ""


def _paper(table: str, row: Row) -> dict[str, float]:
    if table == "table4":
        pr = row.extra.get("paper")
        return {m: float(pr[m]) for m in PAPER} if pr else {}
    return paper_numbers(row.name, row.config)


def write_csv(path: Path, head: Sequence[str], body: Sequence[Sequence[Any]]) -> Path:
    def write(fh) -> None:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(head)
        w.writerows(body)

    return atomic_write(path, write)


def _summary(row: Row, metric: str) -> Mapping[str, float] | None:
    return None if row.result is None else row.result["summary"].get(metric)


def _unavailable(rows: Iterable[Row]) -> list[str]:
    seen: dict[str, str] = {}
    for r in rows:
        if r.reason is not None:
            seen.setdefault(r.label, r.reason)
    return [f"- {label}: not available: {reason}" for label, reason in seen.items()]


def _learned_note(rows: Iterable[Row], zero_shot: str) -> list[str]:
    ck = {}
    for r in rows:
        if r.cell is not None and r.cell.checkpoint is not None:
            ck.setdefault(r.cell.policy if r.cell.policy != "stagrl" else r.label, r.cell)
    if not ck:
        return []
    items = ", ".join(
        f"{name}: `{_display(c.checkpoint)}` (sha256 {c.checkpoint_sha256[:16]})"
        for name, c in ck.items()
    )
    return [f"Learned policies ({zero_shot}, argmax actions): {items}."]


def _offline_note(rows: Iterable[Row], episodes: int) -> list[str]:
    short = {r.label: r.cell.episodes for r in rows if r.cell and r.cell.episodes < episodes}
    return [
        f"{label}: OR-Tools planner, first {n} episodes of each cell only "
        "(`--offline-episodes`; docs/results.md)."
        for label, n in short.items()
    ]


def _head(title: str, rows: Sequence[Row], episodes: int, seed: int, command: str) -> list[str]:
    return [
        f"# {title}",
        "",
        *[line for note in _offline_note(rows, episodes) for line in (note, "")],
        f"Ours: {episodes} episodes per cell, seeds {seed}..{seed + episodes - 1} (disjoint "
        'from training seeds), mean ± 95% Student-t CI. "paper": the paper\'s number '
        "(`stagrl/data/paper_results.json`), — where it has none.",
        "",
        f"Command: `{command}`",
        "",
    ]


def _footer() -> list[str]:
    return [
        "",
        "ART: arrival -> service start; latency: arrival -> completion; our ACR is per "
        "agent-step and the paper's ACR corresponds to our conflict steps (see "
        "docs/results.md, *Where we differ from the paper*).",
    ]


def table2_md(rows: Sequence[Row], episodes: int, seed: int, command: str) -> str:
    out = _head(
        "Table 2: performance under escalating task arrival rates (N = 30)",
        rows,
        episodes,
        seed,
        command,
    )
    out += _learned_note(rows, "trained at N = 30, λ = 0.6 and evaluated zero-shot at every λ")
    t2 = paper_results()["table2"]
    for rate in TABLE2_RATES:
        sub = [r for r in rows if math.isclose(r.config.arrival_rate, rate)]
        published = any(math.isclose(rate, x) for x in t2["arrival_rates"])
        note = "" if published else " (the paper tested it but Table 2 has no column for it)"
        out += ["", f"## λ = {rate:g}{note}", ""]
        header = ["allocator"]
        for m in METRICS:
            header += [HEADERS[m]] + (["paper"] if m in PAPER else [])
        body = []
        for r in sub:
            paper = paper_numbers(r.name, r.config)
            line = [r.label if r.reason is None else f"{r.label} — not available"]
            for m in METRICS:
                line.append(_fmt(_summary(r, m)))
                if m in PAPER:
                    line.append(f"{paper[m]:.1f}" if m in paper else "—")
            body.append(line)
        out += _md_table(header, body)
    miss = _unavailable(rows)
    if miss:
        out += ["", "Not available:", *miss]
    return "\n".join(out + _footer()) + "\n"


def table3_md(rows: Sequence[Row], episodes: int, seed: int, command: str) -> str:
    out = _head(
        "Table 3: TCR (%) under different fleet sizes (λ = 0.8)", rows, episodes, seed, command
    )
    out += _learned_note(
        rows, "the N = 30, λ = 0.6 checkpoints evaluated zero-shot at every N, not retrained per N"
    )
    out.append("")
    header = ["allocator"]
    for n in TABLE3_AGENTS:
        header += [f"N = {n}", "paper"]
    body = []
    labels = list(dict.fromkeys((r.name, r.label) for r in rows))
    for name, label in labels:
        line = [label]
        for n in TABLE3_AGENTS:
            r = next((x for x in rows if x.name == name and x.config.num_agents == n), None)
            line.append(_fmt(_summary(r, "tcr")) if r is not None else "—")
            paper = paper_numbers(name, ScenarioConfig(num_agents=n, arrival_rate=TABLE3_RATE))
            line.append(f"{paper['tcr']:.1f}" if "tcr" in paper else "—")
        if any(x.reason for x in rows if x.name == name):
            line[0] += " — not available"
        body.append(line)
    out += _md_table(header, body)
    miss = _unavailable(rows)
    if miss:
        out += ["", "Not available:", *miss]
    out += ["", "ART and ACR of every cell are in table3.csv."]
    return "\n".join(out + _footer()) + "\n"


def table4_md(rows: Sequence[Row], episodes: int, seed: int, command: str) -> str:
    out = _head(
        "Table 4: ablation of the STA-GRL modules (N = 30, λ = 0.6)", rows, episodes, seed, command
    )
    header = ["variant", "paper's row"]
    for m in METRICS:
        header += [HEADERS[m]] + (["paper"] if m in PAPER else [])
    body = []
    for r in rows:
        pr = r.extra.get("paper") or {}
        line = [
            r.name if r.reason is None else f"{r.name} — not available",
            r.extra.get("description", ""),
        ]
        for m in METRICS:
            line.append(_fmt(_summary(r, m)))
            if m in PAPER:
                line.append(f"{pr[m]:.1f}" if m in pr else "—")
        body.append(line)
    out += _md_table(header, body)
    out += ["", "Checkpoints:"]
    for r in rows:
        if r.cell is not None:
            out.append(
                f"- {r.name}: `{_display(r.cell.checkpoint)}` "
                f"(sha256 {r.cell.checkpoint_sha256[:16]})"
            )
        else:
            out.append(f"- {r.name}: not available: {r.reason}")
    return "\n".join(out + _footer()) + "\n"


# ---------------------------------------------------------------------- Figure 1
def training_log(checkpoint: Path) -> Path | None:
    """The training log committed beside a checkpoint: ``<stem>.progress.csv`` (the copy in
    checkpoints/), else ``progress.csv`` in the checkpoint's folder (a run folder)."""
    for cand in (checkpoint.with_suffix(".progress.csv"), checkpoint.parent / "progress.csv"):
        if cand.is_file():
            return cand
    return None


def _log_mismatch(checkpoint: Path, log: Path) -> str | None:
    """Why ``log`` looks like the log of another run than ``checkpoint`` (None if it fits)."""
    if not checkpoint.is_file():
        return None
    try:
        it = torch.load(checkpoint, map_location="cpu", weights_only=True).get("iteration")
        last = int(np.nanmax(read_progress_iterations(log)))
    except Exception:  # a log or checkpoint we cannot read says nothing about staleness
        return None
    if it is not None and int(it) != last:
        return f"{_display(log)} ends at iteration {last}, {_display(checkpoint)} at {it}"
    return None


def read_progress_iterations(log: Path) -> np.ndarray:
    from stagrl.experiments.plots import read_progress

    return read_progress(log)["iteration"]


def figure1(out: Path, ckpt: Path, ckpt_dir: Path, notices: list[str]) -> dict[str, Any]:
    """Figure 1: smoothed episodic training return of MADDPG, MAPPO and STA-GRL."""
    from stagrl.experiments.plots import return_curves

    logs: dict[str, Path] = {}
    missing: dict[str, str] = {}
    horizon = ScenarioConfig().horizon
    for algo, label in FIG1_ALGOS:
        cands = [ckpt] if algo == "stagrl" else []
        if algo in POLICIES and POLICIES[algo].learned:
            try:
                path = getattr(make_policy(algo, ScenarioConfig()), "checkpoint", None)
                if path is not None:
                    cands.append(Path(path))
            except ValueError:
                pass
        cands.append(ckpt_dir / f"{algo}-n{TABLE4_AGENTS}-l{TABLE4_RATE:g}.pt")
        found = next(((c, lg) for c in cands if (lg := training_log(c)) is not None), None)
        if found is None:
            missing[label] = f"no training log ({_display(cands[-1].with_suffix('.progress.csv'))})"
            notices.append(f"fig1 {label}: {missing[label]}")
            continue
        cand, logs[label] = found
        stale = _log_mismatch(cand, logs[label])
        if stale:
            notices.append(f"fig1 {label}: {stale}")
    png = return_curves(logs, out / "fig1.png", horizon=horizon, missing=missing)
    return {
        "png": _display(png),
        "logs": {k: {"path": _display(v), "sha256": sha256_file(v)} for k, v in logs.items()},
        "missing": missing,
    }


# ---------------------------------------------------------------------- Figure 2
def attention_trace(
    checkpoint: str | Path | None = None,
    seed: int = EVAL_SEED,
    config: ScenarioConfig | None = None,
    window: int = FIG2_WINDOW,
) -> dict[str, Any]:
    """Run one real episode with the STGGA actor (argmax actions) and pick the agent,
    window and three tasks that best show Figure 2's story: long co-observation, an expiry
    and a change of target. Tasks are labelled A, B, C by deadline (A most urgent)."""
    cfg = config or ScenarioConfig(num_agents=FIG2_AGENTS, arrival_rate=FIG2_RATE)
    policy = make_policy("stagrl", cfg, checkpoint=checkpoint)
    actor = policy.actor
    env = SwarmEnv(cfg, num_envs=1)
    obs = env.reset(seeds=[seed])
    n, m = cfg.num_agents, env.num_task_slots
    steps = cfg.horizon
    att = np.full((steps, n, m), np.nan)  # [T, N, M] head-mean alpha, NaN = not observed
    pos = np.zeros((steps, n, 2))
    target = np.full((steps, n), -1)  # target after the step's decision
    state = actor.initial_state(1, n)
    with torch.inference_mode():
        for t in range(steps):
            logits, state, extras = actor(obs, state)
            alpha = extras["attention"].mean(2)[0]  # [N, K]
            ids = obs["task_id"][0]  # [N, K]
            ai, ki = torch.nonzero(ids >= 0, as_tuple=True)
            att[t, ai.numpy(), ids[ai, ki].numpy()] = alpha[ai, ki].double().numpy()
            pos[t] = env.pos[0].double().numpy()
            obs, _r, done, _info = env.step(logits.argmax(-1))
            target[t] = obs["target"][0].numpy()
            if bool(done.all()):
                break
    status = env.status[0].numpy()
    end = env.end_time[0].double().numpy()
    start = env.start_time[0].double().numpy()
    deadline = env.tasks.deadline[0].double().numpy()
    task_pos = env.tasks.pos[0].double().numpy()
    dt = cfg.dt
    seen = np.isfinite(att)  # [T, N, M]
    w = min(window, steps)
    cum = np.concatenate([np.zeros((1, n, m)), seen.cumsum(0)])  # [T+1, N, M]
    best = None
    for s0 in range(0, steps - w + 1, 5):
        counts = cum[s0 + w] - cum[s0]  # [N, M]
        for i in range(n):
            top = np.argsort(-counts[i], kind="stable")[:3]
            if counts[i, top[-1]] < 5:
                continue
            score = float(counts[i, top].sum())
            in_win = [(s0 * dt < end[j] <= (s0 + w) * dt) for j in top]
            if any(status[j] == EXPIRED and in_win[k] for k, j in enumerate(top)):
                score += 40
            tgt = target[s0 : s0 + w, i]
            if any((tgt == j).any() for j in top):
                score += 40
            if best is None or score > best[0]:
                best = (score, s0, i, [int(j) for j in top])
    if best is None:
        raise ValueError(f"no agent observed three tasks for 5 steps in episode {seed}")
    _score, s0, agent, tasks = best
    tasks.sort(key=lambda j: deadline[j])
    labels = ["Task A", "Task B", "Task C"]
    sl = slice(s0, s0 + w)
    dist = np.linalg.norm(pos[sl, agent, None, :] - task_pos[None, tasks, :], axis=-1)  # [W, 3]
    a = att[sl, agent][:, tasks].T  # [3, W]
    d = np.where(np.isfinite(a), dist.T, np.nan)
    expiry, service = {}, {}
    for lab, j in zip(labels, tasks, strict=True):
        step_end = int(round(end[j] / dt)) if math.isfinite(end[j]) else None
        inside = step_end is not None and s0 <= step_end <= s0 + w
        expiry[lab] = step_end if inside and status[j] == EXPIRED else None
        step_start = int(round(start[j] / dt)) if math.isfinite(start[j]) else None
        inside = step_start is not None and s0 <= step_start <= s0 + w
        service[lab] = step_start if inside else None  # an agent reached it
    switches = []
    prev = target[s0 - 1, agent] if s0 > 0 else -1
    for t in range(s0, s0 + w):
        cur = target[t, agent]
        if cur >= 0 and cur != prev:
            switches.append((t, labels[tasks.index(cur)] if cur in tasks else "other"))
        prev = cur
    return {
        "seed": seed,
        "agent": agent,
        "window": [s0, s0 + w - 1],
        "task_ids": tasks,
        "labels": labels,
        "deadline_s": [float(deadline[j]) for j in tasks],
        "step": np.arange(s0, s0 + w),
        "attention": a,
        "distance": d,
        "target": target[sl, agent],
        "expiry_steps": expiry,
        "service_steps": service,
        "switches": switches,
    }


def figure2(out: Path, ckpt: Path, seed: int) -> dict[str, Any]:
    """Figure 2: attention of one agent to three tasks over an execution window."""
    from stagrl.experiments.plots import attention_figure

    trace = attention_trace(ckpt, seed)
    title = (
        f"Figure 2: agent {trace['agent']}, episode {seed} (N = {FIG2_AGENTS}, "
        f"λ = {FIG2_RATE:g}), steps {trace['window'][0]}-{trace['window'][1]}"
    )
    png = attention_figure(trace, out / "fig2.png", title=title)
    head = ["step"] + [f"attention_{lab[-1]}" for lab in trace["labels"]]
    head += [f"distance_{lab[-1]}" for lab in trace["labels"]] + ["target_task_id"]
    body = []
    for k, s in enumerate(trace["step"]):
        body.append(
            [int(s)]
            + [_num(trace["attention"][r, k]) for r in range(3)]
            + [_num(trace["distance"][r, k]) for r in range(3)]
            + [int(trace["target"][k])]
        )
    write_csv(out / "fig2.csv", head, body)
    keep = (
        "seed",
        "agent",
        "window",
        "task_ids",
        "labels",
        "deadline_s",
        "expiry_steps",
        "service_steps",
        "switches",
    )
    return {
        "png": _display(png),
        "csv": _display(out / "fig2.csv"),
        **{k: _jsonable(trace[k]) for k in keep},
    }


# ---------------------------------------------------------------------- the command
def _resolve_dir(path: str | Path | None) -> Path:
    if path is None:
        return repo_root() / Path(DEFAULT_CHECKPOINT).parent
    p = Path(path).expanduser()
    if not p.is_dir():
        raise ValueError(f"--checkpoint-dir {p} is not a folder")
    return p.resolve()


def _resolve_checkpoint(path: str | Path | None) -> Path:
    if path is None:
        return repo_root() / DEFAULT_CHECKPOINT
    p = Path(path).expanduser()
    if not p.is_file():
        raise ValueError(f"--checkpoint {p} not found")
    read_checkpoint(p, algo="stagrl")  # one-line ValueError when it is not one
    return p.resolve()


def expand_targets(targets: Sequence[str]) -> list[str]:
    out: list[str] = []
    for t in targets:
        if t == "all":
            out += list(TARGETS)
        elif t in TARGETS:
            out.append(t)
        else:
            raise ValueError(f"unknown artefact {t!r}; known: {', '.join(TARGETS)}, all")
    return list(dict.fromkeys(out))


def reproduce(
    targets: Sequence[str],
    out: str | Path = "results",
    episodes: int | None = None,
    quick: bool = False,
    seed: int = EVAL_SEED,
    workers: int = 1,
    shard_size: int = DEFAULT_SHARD,
    ray_address: str | None = None,
    checkpoint: str | Path | None = None,
    checkpoint_dir: str | Path | None = None,
    threads: int = 1,
    progress: bool | str = False,
    policies: Sequence[str] | None = None,
    command: str | None = None,
    log: Callable[[str], None] = print,
    offline_episodes: int = OFFLINE_EPISODES,
) -> dict[str, Any]:
    """Produce the requested artefacts under ``out``; returns the manifest entry written.

    The OR-Tools planners (``clairvoyant``, ``rolling-vrptw``) run on the first
    ``offline_episodes`` episodes of each cell (at most ``episodes``).

    ``episodes`` per cell defaults to 500 (``QUICK_EPISODES`` with ``quick``). ``policies``
    restricts the Table 2/3 rows (default: every allocator of :data:`ALLOCATORS`).
    """
    t_start = time.perf_counter()
    targets = expand_targets(targets)
    if episodes is None:
        episodes = QUICK_EPISODES if quick else DEFAULT_EPISODES
    for name, value in (
        ("episodes", episodes),
        ("shard size", shard_size),
        ("workers", workers),
        ("threads", threads),
    ):
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not isinstance(seed, int) or seed < EVAL_SEED:
        raise ValueError(f"seed must be >= {EVAL_SEED} (training uses the seeds below), got {seed}")
    if ray_address is not None:
        import_ray()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; expected a folder")
    ckpt = _resolve_checkpoint(checkpoint)
    ckpt_dir = _resolve_dir(checkpoint_dir)
    command = command or "stagrl reproduce " + " ".join(targets)
    notices: list[str] = []
    if not isinstance(offline_episodes, int) or offline_episodes <= 0:
        raise ValueError(f"offline episodes must be a positive integer, got {offline_episodes!r}")
    planner = _Planner(episodes, seed, notices, offline_episodes)
    tables: dict[str, list[Row]] = {}
    if "table2" in targets:
        tables["table2"] = plan_table2(planner, ckpt, policies)
    if "table3" in targets:
        tables["table3"] = plan_table3(planner, ckpt, policies)
    if "table4" in targets:
        tables["table4"] = plan_table4(planner, ckpt, ckpt_dir)
    if "fig2" in targets and not ckpt.is_file():
        raise ValueError(f"Figure 2 needs an STA-GRL checkpoint; {_display(ckpt)} not found")
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)  # of tables and figures being written when a run was killed
    for line in notices:
        log(f"stagrl: notice: {line}")

    artefacts: dict[str, Any] = {}
    sweep = None
    if tables:
        restore = sigterm_as_interrupt()  # SIGTERM: finished cells kept, workers stopped
        try:
            sweep = run_cells(tables, out, shard_size, workers, ray_address, threads, progress)
        finally:
            restore()
    writers = {"table2": table2_md, "table3": table3_md, "table4": table4_md}
    for table, rows in tables.items():
        head, body = _csv_rows(rows, table)
        write_csv(out / f"{table}.csv", head, body)
        md = writers[table](rows, episodes, seed, command)
        atomic_write(out / f"{table}.md", lambda fh, md=md: fh.write(md))
        artefacts[table] = {
            "csv": _display(out / f"{table}.csv"),
            "md": _display(out / f"{table}.md"),
            "cells": {
                r.cell.key: {
                    "policy": r.cell.policy,
                    "num_agents": r.cell.config.num_agents,
                    "arrival_rate": r.cell.config.arrival_rate,
                    "checkpoint": _display(r.cell.checkpoint),
                    "checkpoint_sha256": r.cell.checkpoint_sha256,
                    "seconds": r.result.get("seconds"),
                    "resumed": r.result.get("resumed"),
                }
                for r in rows
                if r.cell is not None and r.result is not None
            },
            "not_available": {r.label: r.reason for r in rows if r.reason is not None},
        }
        log(f"wrote {out / f'{table}.csv'} and {out / f'{table}.md'}")
    if "fig1" in targets:
        t0 = time.perf_counter()
        artefacts["fig1"] = figure1(out, ckpt, ckpt_dir, notices)
        artefacts["fig1"]["wall_s"] = round(time.perf_counter() - t0, 2)
        log(f"wrote {out / 'fig1.png'}")
    if "fig2" in targets:
        t0 = time.perf_counter()
        artefacts["fig2"] = figure2(out, ckpt, seed)
        artefacts["fig2"]["wall_s"] = round(time.perf_counter() - t0, 2)
        log(f"wrote {out / 'fig2.png'}")
    wall = time.perf_counter() - t_start
    run = {
        "command": command,
        "targets": targets,
        "episodes_per_cell": episodes,
        "quick": quick,
        "episode_seeds": [seed, seed + episodes - 1],
        "shard_size": shard_size,
        "executor": f"ray ({ray_address})" if ray_address else f"local, {workers} process(es)",
        "threads": threads,
        "sweep": sweep,
        "wall_s": round(wall, 2),
        "notices": notices,
    }
    manifest = _write_manifest(out, run, artefacts, tables)
    log(f"wrote {out / 'manifest.json'} ({wall:.1f} s)")
    return manifest


def _write_manifest(out: Path, run: dict, artefacts: dict, tables: Mapping) -> dict[str, Any]:
    """Merge this run into ``out/manifest.json`` (artefacts of earlier runs are kept)."""
    from stagrl import __version__

    path = out / "manifest.json"
    try:
        old = json.loads(path.read_text("utf-8"))
    except (OSError, ValueError):
        old = {}
    hashes = dict(old.get("checkpoints", {})) if isinstance(old, dict) else {}
    for rows in tables.values():
        for r in rows:
            if r.cell is not None and r.cell.checkpoint is not None:
                hashes[_display(r.cell.checkpoint)] = r.cell.checkpoint_sha256
    merged_art = dict(old.get("artefacts", {})) if isinstance(old, dict) else {}
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    for name, entry in artefacts.items():
        merged_art[name] = {**entry, "run": run["command"], "created_utc": now}
    manifest = {
        "stagrl_version": __version__,
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "created_utc": now,
        "eval_seed": EVAL_SEED,
        "last_run": run,
        "checkpoints": hashes,
        "artefacts": merged_art,
    }
    write_json(path, _jsonable(manifest))
    return manifest


def default_workers() -> int:
    """Local worker processes: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)

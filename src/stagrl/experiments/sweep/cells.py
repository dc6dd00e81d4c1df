"""Running a sweep's cells: the cell cache on disk and the shards that fill it.

A cell is split into *shards* of ``shard_size`` consecutive seeds; each shard is one
:func:`run_shard` job on an executor (``stagrl.experiments.distributed``), and a cell's
per-episode metrics are its shards' concatenated in seed order. Episodes are pure
functions of their seeds and policies are reset per shard with the shard's seeds, so the
numbers do not depend on where or how a cell was split.

A finished cell is written at once to ``<out>/<table>/cells/<key>.json`` (spec,
per-episode metrics, summary; atomically); a rerun reuses a file whose spec matches
(:meth:`~stagrl.experiments.sweep.plan.Cell.spec`), so an interrupted sweep resumes.
"""

from __future__ import annotations

import datetime
import json
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from stagrl.config import ScenarioConfig
from stagrl.env.metrics import summarize
from stagrl.experiments.distributed import Job, make_executor
from stagrl.experiments.evaluate import _jsonable, run_episodes, write_json
from stagrl.experiments.sweep.files import display, sha256_file
from stagrl.experiments.sweep.plan import Cell, Row
from stagrl.outputs import remove_stale_temps
from stagrl.policies import POLICIES, make_policy
from stagrl.utils import atomic_write

ShardResult = tuple[dict[str, np.ndarray], float, float]
# an offline planner's numbers stored per episode beside the metrics (``plan_<key>``)
PLAN_METRICS = ("predicted_tcr", "hit_time_limit", "solve_seconds", "searches")


# ---------------------------------------------------------------------- one shard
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
) -> ShardResult:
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
    if hasattr(pol, "plan_metrics"):  # offline planners: each plan's search, per episode
        plan = pol.plan_metrics(list(range(seed, seed + episodes)))
        for key in PLAN_METRICS:
            out[f"plan_{key}"] = np.asarray(plan[key], dtype=np.float64)
    return out, time.perf_counter() - t0, time.process_time() - c0


@dataclass
class Shard:
    cell: int  # index into the cells being computed
    start: int  # first episode offset within the cell
    count: int
    cost: float


def shards(cells: Sequence[Cell], shard_size: int) -> list[Shard]:
    """Every cell's shards, slowest first (``Policy.cost`` per episode-agent)."""
    out = []
    for i, c in enumerate(cells):
        cost = POLICIES[c.policy].cost if c.policy in POLICIES else 1.0
        weight = cost * c.config.num_agents * (0.5 + c.config.arrival_rate)
        for start in range(0, c.episodes, shard_size):
            count = min(shard_size, c.episodes - start)
            out.append(Shard(i, start, count, weight * count))
    # slowest first: greedy list scheduling then keeps the workers evenly busy
    return sorted(out, key=lambda s: -s.cost)


def _job(c: Cell, s: Shard, threads: int) -> Job:
    args = (c.policy, c.config.to_dict(), c.kwargs, c.seed + s.start, s.count, threads,
            c.checkpoint_sha256)  # fmt: skip
    ship = (c.checkpoint, c.checkpoint_sha256) if c.checkpoint is not None else None
    return Job(args, tag=s, ship=ship)


# ---------------------------------------------------------------------- cell files
def cell_path(out: Path, table: str, key: str) -> Path:
    return out / table / "cells" / f"{key}.json"


def load_cell(path: Path, spec: Mapping[str, Any]) -> dict[str, Any] | None:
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


def cell_payload(cell: Cell, per: Mapping[str, np.ndarray], seconds: float) -> dict:
    from stagrl import __version__

    return _jsonable(
        {
            "spec": cell.spec(),
            "key": cell.key,
            "checkpoint": display(cell.checkpoint),
            "stagrl_version": __version__,
            "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "seconds": seconds,
            "summary": summarize(dict(per)),
            "per_episode": dict(per),
        }
    )


# ---------------------------------------------------------------------- the sweep
def _index(tables: Mapping[str, Sequence[Row]]) -> tuple[dict[str, Cell], dict[str, list]]:
    """The distinct cells of ``tables`` by identity, and the (table, row) pairs using each."""
    unique: dict[str, Cell] = {}
    where: dict[str, list[tuple[str, Row]]] = {}
    for table, rows in tables.items():
        for row in rows:
            if row.cell is not None:
                ident = row.cell.ident()
                unique.setdefault(ident, row.cell)
                where.setdefault(ident, []).append((table, row))
    return unique, where


def _found(out: Path, unique: dict[str, Cell], where: dict[str, list]) -> dict[str, dict]:
    """The cells already written under ``out`` (under any table that uses them)."""
    results: dict[str, dict[str, Any]] = {}
    for ident, cell in unique.items():
        for table, row in where[ident]:
            found = load_cell(cell_path(out, table, row.cell.key), cell.spec())
            if found is not None:
                results[ident] = found
                break
    return results


class _Collector:
    """Gathers each cell's shards as they finish; a cell whose shards are all in is
    written at once (atomically) under every table that uses it, and logged."""

    def __init__(self, out, todo, where, results, unique, shard_size, bar, progress) -> None:
        self.out, self.todo, self.where, self.results = out, todo, where, results
        self.unique, self.bar, self.progress = unique, bar, progress
        self.idents = [c.ident() for c in todo]
        self.expected = {i: len(range(0, c.episodes, shard_size)) for i, c in enumerate(todo)}
        self.parts: dict[int, dict[int, ShardResult]] = {}
        self.cpu: dict[int, float] = {}
        self.total_eps, self.done_eps = sum(c.episodes for c in todo), 0
        self.t_start = time.perf_counter()

    def write(self, ident: str, payload: dict) -> None:
        for table, row in self.where[ident]:
            path = cell_path(self.out, table, row.cell.key)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_json(path, payload)

    def done(self, job: Job, result: ShardResult) -> None:
        s: Shard = job.tag
        self.bar.update(s.count)
        got = self.parts.setdefault(s.cell, {})
        got[s.start] = result
        cell = self.todo[s.cell]
        if len(got) < self.expected[s.cell]:
            return
        ordered = [got[k] for k in sorted(got)]
        per = {k: np.concatenate([p[0][k] for p in ordered]) for k in ordered[0][0]}
        seconds = float(sum(p[1] for p in ordered))
        self.cpu[s.cell] = float(sum(p[2] for p in ordered))
        self.write(self.idents[s.cell], cell_payload(cell, per, seconds))  # atomic, per cell
        self.results[self.idents[s.cell]] = {
            "per_episode": per, "seconds": seconds, "resumed": False
        }  # fmt: skip
        del self.parts[s.cell]
        self.done_eps += cell.episodes
        if self.progress == "lines":
            self._line(cell, per)

    def _line(self, cell: Cell, per: dict[str, np.ndarray]) -> None:
        elapsed = time.perf_counter() - self.t_start
        eta = elapsed * (self.total_eps - self.done_eps) / self.done_eps
        tcr = per.get("tcr", np.array([np.nan]))
        mean = float(np.nanmean(tcr)) if np.isfinite(tcr).any() else float("nan")
        print(
            f"reproduce: cell {cell.key} done ({len(self.results)}/{len(self.unique)} cells, "
            f"{self.done_eps}/{self.total_eps} episodes computed), {elapsed / 60:.1f} min, "
            f"ETA {eta / 60:.1f} min; TCR {mean:.1f}%",
            file=sys.stderr, flush=True,
        )  # fmt: skip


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
    unique, where = _index(tables)
    results = _found(out, unique, where)
    todo = [c for i, c in unique.items() if i not in results]
    plan = shards(todo, shard_size)
    bar = tqdm(
        total=sum(c.episodes for c in todo),
        desc="reproduce",
        unit="episode",
        disable=progress is not True,
        dynamic_ncols=True,
    )
    sink = _Collector(out, todo, where, results, unique, shard_size, bar, progress)
    t0 = time.perf_counter()
    with bar:
        if plan:
            executor = make_executor(workers, ray_address, threads, len(plan))
            executor.run(run_shard, [_job(todo[s.cell], s, threads) for s in plan], sink.done)
    # cells found on disk for one table are copied to the others that need them
    for ident in unique:
        for table, row in where[ident]:
            path = cell_path(out, table, row.cell.key)
            if results[ident]["resumed"] and load_cell(path, row.cell.spec()) is None:
                r = results[ident]
                sink.write(ident, cell_payload(row.cell, r["per_episode"], r["seconds"] or 0.0))
            row.result = {**results[ident], "summary": summarize(results[ident]["per_episode"])}
    idents, cpu = sink.idents, sink.cpu
    return {
        "cells": len(unique),
        "computed": len(todo),
        "resumed": len(unique) - len(todo),
        "shards": len(plan),
        "episodes_computed": sum(c.episodes for c in todo),
        "wall_s": round(time.perf_counter() - t0, 2),
        "shard_wall_s": round(
            sum(r["seconds"] or 0.0 for i, r in results.items() if i in idents), 2
        ),
        "shard_cpu_s": round(sum(cpu.values()), 2),
    }

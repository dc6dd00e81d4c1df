"""``stagrl reproduce``: the paper's Tables 2-4 and Figures 1-2 in one command.

A sweep is a set of *cells*: one allocator on one scenario (N, lambda) over the episodes
``seed .. seed + episodes - 1`` (``seed`` defaults to :data:`EVAL_SEED`, above every training
seed). :func:`reproduce` plans every requested table's cells with one planner
(``stagrl.experiments.sweep.plan``), runs those not cached yet in shards of ``shard_size``
consecutive seeds (``sweep.cells``) in this process, in a local process pool (``workers``)
or as Ray tasks (``ray_address``; ``stagrl.experiments.distributed``), writes the tables
(``sweep.tables``) and figures (``sweep.figures``), then the manifest. Episodes are pure
functions of their seeds and policies are reset per shard with the shard's seeds, so the
numbers do not depend on where or how a cell was split.

Outputs under ``out`` (default ``results/``):

- ``<table>/cells/<key>.json``: one finished cell (spec, per-episode metrics, summary),
  written atomically; a rerun skips cells whose file has the same spec (scenario, seeds,
  episodes, policy options, checkpoint sha256), so an interrupted sweep resumes.
- ``<table>.csv`` (one row per cell) and ``<table>.md`` (ours beside the paper's numbers,
  ``stagrl/data/paper_results.json``), for table2, table3 and table4.
- ``fig1.png`` (training return curves), ``fig1-seeds.png`` (held-out TCR during
  training, bands over training seeds), ``fig2.png`` + ``fig2.csv`` (attention trace).
- ``manifest.json``: seeds, episodes, checkpoints' sha256, versions, wall times, notices.

Allocators that cannot be built (no checkpoint yet, not registered) are rows marked
"not available: <reason>" in the markdown and left out of the CSV; an explicitly given
path (``checkpoint``, ``checkpoint_dir``) that does not exist is a ``ValueError``.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.experiments.distributed import import_ray
from stagrl.experiments.evaluate import EVAL_SEED, OFFLINE_EPISODES, _jsonable, write_json
from stagrl.experiments.lifecycle import sigterm_as_interrupt
from stagrl.experiments.sweep.cells import run_cells, run_shard
from stagrl.experiments.sweep.figures import FIG1_ALGOS, FIG2_WINDOW, figure1, figure2
from stagrl.experiments.sweep.files import display, sha256_file
from stagrl.experiments.sweep.plan import (
    ALLOCATORS,
    QUICK_OFFLINE_OPTIONS,
    TABLE2_AGENTS,
    TABLE2_RATES,
    TABLE3_AGENTS,
    TABLE3_RATE,
    TABLE4_AGENTS,
    TABLE4_RATE,
    TABLES,
    Cell,
    Planner,
    Row,
    plan_tables,
)
from stagrl.experiments.sweep.tables import MARKDOWN, csv_rows, write_csv
from stagrl.outputs import remove_stale_temps
from stagrl.policies.learned import DEFAULT_CHECKPOINT, read_checkpoint, repo_root
from stagrl.utils import atomic_write

TARGETS = (*TABLES, "fig1", "fig2")
DEFAULT_EPISODES = 500  # per cell, as in the paper
QUICK_EPISODES = 4
DEFAULT_SHARD = 250

__all__ = [
    "ALLOCATORS",
    "Cell",
    "DEFAULT_EPISODES",
    "DEFAULT_SHARD",
    "FIG1_ALGOS",
    "FIG2_WINDOW",
    "OFFLINE_EPISODES",
    "QUICK_EPISODES",
    "Row",
    "ScenarioConfig",
    "TABLE2_AGENTS",
    "TABLE2_RATES",
    "TABLE3_AGENTS",
    "TABLE3_RATE",
    "TABLE4_AGENTS",
    "TABLE4_RATE",
    "TABLES",
    "TARGETS",
    "default_workers",
    "expand_targets",
    "reproduce",
    "run_shard",
    "sha256_file",
]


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
    _check_counts(episodes=episodes, shard_size=shard_size, workers=workers, threads=threads,
                  seed=seed, offline_episodes=offline_episodes)  # fmt: skip
    if ray_address is not None:
        import_ray()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; expected a folder")
    ckpt = _resolve_checkpoint(checkpoint)
    ckpt_dir = _resolve_dir(checkpoint_dir)
    command = command or "stagrl reproduce " + " ".join(targets)
    notices: list[str] = []
    quick_opts = QUICK_OFFLINE_OPTIONS if quick else None
    planner = Planner(episodes, seed, notices, offline_episodes, quick_opts)
    tables = plan_tables(targets, planner, ckpt, ckpt_dir, policies)
    if "fig2" in targets and not ckpt.is_file():
        raise ValueError(f"Figure 2 needs an STA-GRL checkpoint; {display(ckpt)} not found")
    remove_stale_temps(out)  # of tables and figures being written when a run was killed
    for line in notices:
        log(f"stagrl: notice: {line}")

    artefacts: dict[str, Any] = {}
    sweep = _sweep(tables, out, shard_size, workers, ray_address, threads, progress)
    # made once the workers (or the Ray cluster) ran: a sweep that cannot start leaves none
    out.mkdir(parents=True, exist_ok=True)
    for table, rows in tables.items():
        artefacts[table] = _write_table(out, table, rows, episodes, seed, command)
        log(f"wrote {out / f'{table}.csv'} and {out / f'{table}.md'}")
    artefacts.update(_write_figures(out, targets, ckpt, ckpt_dir, seed, notices, log))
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


def _sweep(tables: Mapping, out: Path, *run_args: Any) -> dict[str, Any] | None:
    """:func:`run_cells` over ``tables`` (None when there are none)."""
    if not tables:
        return None
    restore = sigterm_as_interrupt()  # SIGTERM: finished cells kept, workers stopped
    try:
        return run_cells(tables, out, *run_args)
    finally:
        restore()


def _write_figures(
    out: Path, targets: Sequence[str], ckpt: Path, ckpt_dir: Path, seed: int,
    notices: list[str], log: Callable[[str], None],
) -> dict[str, Any]:  # fmt: skip
    """Figures 1 and 2 where ``targets`` ask for them; their manifest entries."""
    made: dict[str, Any] = {}
    if "fig1" in targets:
        t0 = time.perf_counter()
        made["fig1"] = figure1(out, ckpt, ckpt_dir, notices)
        made["fig1"]["wall_s"] = round(time.perf_counter() - t0, 2)
        log(f"wrote {out / 'fig1.png'} and {out / 'fig1-seeds.png'}")
    if "fig2" in targets:
        t0 = time.perf_counter()
        made["fig2"] = figure2(out, ckpt, seed)
        made["fig2"]["wall_s"] = round(time.perf_counter() - t0, 2)
        log(f"wrote {out / 'fig2.png'}")
    return made


def _check_counts(*, seed: int, offline_episodes: int, **counts: int) -> None:
    """One-line ``ValueError`` unless every count is a positive integer and ``seed`` is a
    test seed (training uses the seeds below :data:`EVAL_SEED`)."""
    for name, value in counts.items():
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{name.replace('_', ' ')} must be a positive integer, got {value!r}")
    if not isinstance(seed, int) or seed < EVAL_SEED:
        raise ValueError(f"seed must be >= {EVAL_SEED} (training uses the seeds below), got {seed}")
    if not isinstance(offline_episodes, int) or offline_episodes <= 0:
        raise ValueError(f"offline episodes must be a positive integer, got {offline_episodes!r}")


def _write_table(
    out: Path, table: str, rows: Sequence[Row], episodes: int, seed: int, command: str
) -> dict[str, Any]:
    """``OUT/<table>.csv`` and ``.md``; returns the table's manifest entry."""
    head, body = csv_rows(rows, table)
    write_csv(out / f"{table}.csv", head, body)
    md = MARKDOWN[table](rows, episodes, seed, command)
    atomic_write(out / f"{table}.md", lambda fh: fh.write(md))
    return {
        "csv": display(out / f"{table}.csv"),
        "md": display(out / f"{table}.md"),
        "cells": {
            r.cell.key: {
                "policy": r.cell.policy,
                "num_agents": r.cell.config.num_agents,
                "arrival_rate": r.cell.config.arrival_rate,
                "checkpoint": display(r.cell.checkpoint),
                "checkpoint_sha256": r.cell.checkpoint_sha256,
                "seconds": r.result.get("seconds"),
                "resumed": r.result.get("resumed"),
            }
            for r in rows
            if r.cell is not None and r.result is not None
        },
        "not_available": {r.label: r.reason for r in rows if r.reason is not None},
    }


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
                hashes[display(r.cell.checkpoint)] = r.cell.checkpoint_sha256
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

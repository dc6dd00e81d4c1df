"""``stagrl report``: docs/results.md generated from the reproduction's cells.

Two steps, each a pure function of files:

1. :func:`collect` reads the cell files ``<results>/<table>/cells/*.json`` that ``stagrl
   reproduce`` writes (and the commands in its ``manifest.json``) and keeps what the page
   needs: per cell its spec (allocator, N, lambda, seeds, checkpoint sha256), the mean ±
   95 % CI of each table metric, and the per-episode counts (completed, expired, arrived)
   from which TCR and completed/arrived are recomputed exactly for paired differences.
   :func:`write_data` stores that as JSON lines (``docs/data/cells.jsonl``, committed).
2. :func:`render` turns the stored cells, the plan of the tables
   (:mod:`stagrl.experiments.sweep.plan`), the paper's numbers and the studies in
   ``docs/studies/`` into the page: the answer and leaderboard at N = 30, lambda = 0.6
   first, then Tables 2, 3 and 4, then one line per study. A planned cell absent from the
   data is listed as missing; nothing is filled in.

So the page is current when ``render(load_data(docs/data/cells.jsonl))`` equals
docs/results.md byte for byte (``tests/test_report.py``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stagrl.config import ScenarioConfig
from stagrl.env.metrics import mean_ci
from stagrl.experiments.evaluate import TABLE_METRICS
from stagrl.experiments.sweep.plan import _OBSERVATION_ONLY, TABLES
from stagrl.utils import atomic_write

FORMAT = "stagrl-report-cells/1"
DEFAULT_DATA = Path("docs/data/cells.jsonl")
DEFAULT_PAGE = Path("docs/results.md")
COUNTS = ("completed", "expired", "arrived")
METRICS = tuple(key for key, _ in TABLE_METRICS)


# ---------------------------------------------------------------------- the stored cells
@dataclass
class CellData:
    """One stored cell: its spec, the summary of each table metric and per-episode
    counts (``[K]`` each, K = ``episodes``)."""

    table: str
    key: str
    policy: str
    num_agents: int
    arrival_rate: float
    seed: int
    episodes: int
    summary: dict[str, tuple[float, float, int]]  # metric -> (mean, ci95, n)
    counts: dict[str, list[int | float]]
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None
    created_utc: str | None = None
    scenario_changes: dict[str, Any] | None = None
    per_episode: dict[str, list[float | None]] | None = None  # when counts do not give it

    def metric(self, name: str) -> np.ndarray:
        """Per-episode ``tcr`` or ``completion_rate`` (eq. of env/metrics.py), ``[K]``."""
        if self.per_episode and name in self.per_episode:
            return np.array([math.nan if v is None else v for v in self.per_episode[name]])
        return _ratio(self.counts, name)


def _ratio(counts: Mapping[str, Sequence[float]], name: str) -> np.ndarray:
    """TCR = completed / (completed + expired), completed/arrived, in %; NaN where the
    denominator is 0: the same float64 operations as MetricAccumulator.episode."""
    done = np.asarray(counts["completed"], dtype=np.float64)
    if name == "tcr":
        den = done + np.asarray(counts["expired"], dtype=np.float64)
    elif name == "completion_rate":
        den = np.asarray(counts["arrived"], dtype=np.float64)
    else:
        raise ValueError(f"no per-episode {name!r} in the stored cells")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, 100.0 * done / den, math.nan)


def _num(x: Any) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def _count(x: Any) -> int | float:
    """A per-episode count, written as an integer when it is one (a third of the bytes)."""
    x = float(x)
    return int(x) if x.is_integer() else x


def _scenario_changes(config: Mapping[str, Any]) -> dict[str, Any]:
    base = ScenarioConfig(num_agents=config["num_agents"], arrival_rate=config["arrival_rate"])
    ref = json.loads(json.dumps(base.to_dict()))  # as a cell file stores it (tuples as lists)
    return {
        k: v
        for k, v in config.items()
        if k in ref and v != ref[k] and not (k in _OBSERVATION_ONLY and not v)
    }


def cell_from_file(table: str, path: Path) -> CellData:
    """A ``stagrl reproduce`` cell file reduced to what the page needs."""
    try:
        data = json.loads(path.read_text("utf-8"))
        spec, per = data["spec"], data["per_episode"]
        cfg = spec["config"]
        counts = {k: [_count(v) for v in per[k]] for k in COUNTS}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a `stagrl reproduce` cell file ({exc!r})") from None
    summary = {}
    for m in METRICS:
        values = np.array([math.nan if v is None else v for v in per.get(m, [])], dtype=float)
        mean, half, n = mean_ci(values)
        summary[m] = (_num(mean), _num(half), n)
    cell = CellData(
        table=table,
        key=path.stem,
        policy=spec["policy"],
        num_agents=int(cfg["num_agents"]),
        arrival_rate=float(cfg["arrival_rate"]),
        seed=int(spec["seed"]),
        episodes=int(spec["episodes"]),
        summary=summary,
        counts=counts,
        checkpoint=data.get("checkpoint"),
        checkpoint_sha256=spec.get("checkpoint_sha256"),
        created_utc=data.get("created_utc"),
        scenario_changes=_scenario_changes(cfg) or None,
    )
    for m in ("tcr", "completion_rate"):  # keep the stored values where counts differ
        if m not in per:  # a cell written before the metric existed
            continue
        stored = np.array([math.nan if v is None else v for v in per[m]], dtype=float)
        if not np.array_equal(stored, _ratio(counts, m), equal_nan=True):
            cell.per_episode = {**(cell.per_episode or {}), m: [_num(v) for v in stored]}
    return cell


def collect(results: Path, tables: Sequence[str] = TABLES) -> dict[str, Any]:
    """The cells and commands of every table of ``tables`` under ``results``:
    ``{"tables": {table: {"command", "created_utc"}}, "cells": [CellData]}``."""
    if not results.is_dir():
        raise ValueError(f"--from {results}: no such folder")
    try:
        manifest = json.loads((results / "manifest.json").read_text("utf-8"))
    except (OSError, ValueError):
        manifest = {}
    artefacts = manifest.get("artefacts", {}) if isinstance(manifest, dict) else {}
    meta, cells = {}, []
    for table in tables:
        paths = sorted((results / table / "cells").glob("*.json"))
        if not paths:
            continue
        art = artefacts.get(table, {})
        meta[table] = {"command": art.get("run"), "created_utc": art.get("created_utc")}
        cells += [cell_from_file(table, p) for p in paths]
    if not cells:
        raise ValueError(f"--from {results} holds no <table>/cells/*.json of {', '.join(tables)}")
    return {"tables": meta, "cells": cells}


def combine(collected: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Several :func:`collect` results as one: a table found in several folders gets the
    cells of all of them (a later folder's cell replaces an earlier one of the same key)
    and their commands, in order, joined by ``;`` (its latest ``created_utc``)."""
    tables: dict[str, dict] = {}
    cells: dict[tuple[str, str], CellData] = {}
    for part in collected:
        for table, meta in part["tables"].items():
            have = tables.setdefault(table, {"command": None, "created_utc": None})
            commands = [c for c in (have["command"], meta.get("command")) if c]
            have["command"] = " ; ".join(dict.fromkeys(commands)) or None
            stamps = [t for t in (have["created_utc"], meta.get("created_utc")) if t]
            have["created_utc"] = max(stamps) if stamps else None
        cells.update({(c.table, c.key): c for c in part["cells"]})
    return {"tables": tables, "cells": [cells[k] for k in sorted(cells)]}


def merge(old: Mapping[str, Any], new: Mapping[str, Any]) -> dict[str, Any]:
    """``old`` with every table that ``new`` has replaced by ``new``'s (a table's cells
    come from one results folder)."""
    tables = {**old.get("tables", {}), **new["tables"]}
    cells = [c for c in old.get("cells", []) if c.table not in new["tables"]] + list(new["cells"])
    return {"tables": tables, "cells": sorted(cells, key=lambda c: (c.table, c.key))}


def write_data(data: Mapping[str, Any], path: Path) -> Path:
    """JSON lines: a header, then one cell per line in (table, key) order."""
    head = {"format": FORMAT, "tables": dict(sorted(data["tables"].items()))}
    lines = [json.dumps(head, sort_keys=True)]
    for c in sorted(data["cells"], key=lambda c: (c.table, c.key)):
        record = {k: v for k, v in vars(c).items() if v is not None}
        lines.append(json.dumps(record, sort_keys=True, separators=(",", ":")))
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda fh: fh.write("\n".join(lines) + "\n"))


def load_data(path: Path) -> dict[str, Any]:
    """What :func:`write_data` wrote (``ValueError`` naming the file otherwise)."""
    try:
        lines = path.read_text("utf-8").splitlines()
        head = json.loads(lines[0])
        if head.get("format") != FORMAT:
            raise ValueError(f"format {head.get('format')!r}, expected {FORMAT!r}")
        cells = []
        for line in lines[1:]:
            record = json.loads(line)
            record["summary"] = {k: tuple(v) for k, v in record["summary"].items()}
            cells.append(CellData(**record))
    except (OSError, IndexError, ValueError, TypeError, AttributeError) as exc:
        raise ValueError(f"{path}: not a `stagrl report` data file ({exc})") from None
    return {"tables": head.get("tables", {}), "cells": cells}


def paired(a: CellData, b: CellData, metric: str) -> tuple[float | None, float | None, int]:
    """Mean, 95 % CI half-width and count of ``a - b`` per episode, over the first episodes
    both ran (same first seed only; else no difference)."""
    if a.seed != b.seed:
        return None, None, 0
    x, y = a.metric(metric), b.metric(metric)
    n = min(len(x), len(y))
    mean, half, k = mean_ci(x[:n] - y[:n])
    return _num(mean), _num(half), k

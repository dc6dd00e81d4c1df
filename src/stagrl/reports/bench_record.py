"""Benchmark records: what ``stagrl bench ... --record FILE`` appends, one JSON line each.

A record holds the command as typed, when and where it ran (UTC time, commit, CPUs, the
load average before and after: whether the machine was idle), the arguments that chose
the work (``params``) and the benchmark's rows as it printed them. docs/performance.md is
rendered from these records (:mod:`stagrl.reports.performance_page`), never typed.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from stagrl.utils import atomic_write

FORMAT = "stagrl-bench/1"
DEFAULT_BENCH_DATA = Path("docs/data/bench.jsonl")
_NOT_PARAMS = {"command", "target", "record", "argv", "func"}


def load_average() -> list[float]:
    """The 1, 5 and 15-minute load averages (empty where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return []


def _commit() -> str | None:
    """The checkout's short commit, with ``+`` when it has uncommitted changes to tracked
    files; None outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
            timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+" if dirty else "") if rev else None


def _plain(value: Any) -> Any:
    """``value`` as JSON: numbers as float/int/bool (NaN as None), containers recursively."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return None if not math.isfinite(value) else float(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Sequence):
        return [_plain(v) for v in value]
    if hasattr(value, "item"):  # numpy / torch scalars
        return _plain(value.item())
    return str(value)


def make_record(
    bench: str, argv: Sequence[str], params: Mapping[str, Any], rows: Sequence[Mapping],
    load_before: Sequence[float], started: float, threads: int,
) -> dict[str, Any]:  # fmt: skip
    """One record of a finished benchmark (``started``: its ``time.time()`` at start)."""
    return {
        "format": FORMAT,
        "bench": bench,
        "command": " ".join(["stagrl", *argv]),
        "utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime(started)),
        "seconds": round(time.time() - started, 1),
        "commit": _commit(),
        "cpus": os.cpu_count(),
        "threads": threads,
        "load_before": list(load_before),
        "load_after": load_average(),
        "params": _plain({k: v for k, v in params.items() if k not in _NOT_PARAMS}),
        "rows": _plain(list(rows)),
    }


def append_record(path: str | os.PathLike[str], record: Mapping[str, Any]) -> None:
    """Add ``record`` to the JSON-lines file ``path`` under its lock: the file is rewritten
    whole through a temporary file, so a failure leaves the earlier records as they were."""
    from stagrl.outputs import lock_file

    target = Path(path)
    lock = lock_file(target, "--record")
    try:
        old = target.read_text("utf-8") if target.is_file() else ""
        if old and not old.endswith("\n"):
            old += "\n"
        line = json.dumps(record, sort_keys=True) + "\n"
        atomic_write(target, lambda fh: fh.write(old + line))
    finally:
        lock.release(remove=True)


def load_records(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every record of ``path`` in file order (``ValueError`` naming the line if one is
    not a record)."""
    records = []
    for i, line in enumerate(Path(path).read_text("utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{i}: not JSON ({exc.msg})") from None
        if not isinstance(rec, dict) or rec.get("format") != FORMAT:
            raise ValueError(f"{path}:{i}: not a {FORMAT} record")
        records.append(rec)
    return records

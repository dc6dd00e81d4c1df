"""docs/performance.md, rendered from benchmark records and the list of targets.

The records are what ``stagrl bench ... --record docs/data/bench.jsonl`` appended
(:mod:`stagrl.reports.bench_record`); the targets, with what bounds each, are
``docs/data/performance.toml``. :func:`render` is a pure function of the two, so the page
is current when ``render(...)`` equals it byte for byte (``tests/test_report.py``).

A target names its benchmark (``bench``), the arguments its record must have been run
with (``where``; ``absent``: arguments that must be unset), the row (``row``), the
measure (``metric``) and the bound (``op``, ``value``); ``per`` divides the metric by the
same metric of another row of the same record (a ratio measured in one run).
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from stagrl.reports.bench_record import load_records

DEFAULT_TARGETS = Path("docs/data/performance.toml")
DEFAULT_PERFORMANCE_PAGE = Path("docs/performance.md")
LATEST_RUNS = 12  # distinct commands shown under *Latest runs*
_MIB = 2**20

# bench -> the row columns shown for it: (key, heading, format)
COLUMNS: dict[str, tuple[tuple[str, str, str], ...]] = {
    "env": (
        ("env", "env", "s"), ("num_envs", "E", "d"), ("steps", "steps", "d"),
        ("agent_steps_per_s", "agent-steps/s", ",.0f"),
        ("agent_steps_per_cpu_s", "per CPU-s", ",.0f"),
    ),
    "scale": (
        ("num_agents", "N", ",d"), ("num_envs", "E", "d"), ("relay", "relay", "onoff"),
        ("us_per_agent_step", "CPU µs/agent-step", ".2f"), ("ratio", "× N = 30", ".2f"),
        ("wall_s", "wall s", ".1f"), ("peak_rss", "peak RSS MiB", "mib"),
        ("bytes_per_agent", "bytes/agent", ",.0f"),
    ),
    "evaluate": (
        ("allocator", "allocator", "s"), ("seconds", "s", ".1f"),
        ("us_per_agent_step", "µs/agent-step", ".2f"), ("ratio", "× baseline", ".2f"),
        ("tcr", "TCR", ".2f"), ("peak_rss_bytes", "peak RSS MiB", "mib"),
    ),
    "train": (
        ("agent_steps_per_s", "agent-steps/s", ",.0f"),
        ("agent_steps_per_cpu_s", "per CPU-s", ",.0f"), ("rollout_s", "rollout s", ".1f"),
        ("update_s", "update s", ".1f"), ("other_s", "other s", ".1f"),
        ("decisions_per_s", "decisions/s", ",.0f"),
        ("env_agent_steps_per_s", "simulator", ",.0f"), ("ratio", "simulator ×", ".1f"),
    ),
    "policy": (("p50_ms", "p50 ms", ".2f"), ("p90_ms", "p90 ms", ".2f"), ("observed_k", "K", "d")),
    "features": (
        ("features", "features", "onoff"), ("num_envs", "E", "d"),
        ("agent_steps_per_s", "agent-steps/s", ",.0f"),
        ("agent_steps_per_cpu_s", "per CPU-s", ",.0f"), ("ratio", "on / plain", ".2f"),
    ),
}  # fmt: skip


def load_targets(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The page's settings and targets (``ValueError`` naming what is wrong)."""
    try:
        data = tomllib.loads(Path(path).read_text("utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not TOML ({exc})") from None
    for i, target in enumerate(data.get("target", [])):
        missing = {"name", "bench", "metric", "op", "value"} - set(target)
        if missing:
            raise ValueError(f"{path}: target {i + 1} lacks {', '.join(sorted(missing))}")
        if target["op"] not in ("<=", ">="):
            raise ValueError(f"{path}: target {target['name']!r}: op must be <= or >=")
        if target["bench"] not in COLUMNS:
            raise ValueError(f"{path}: target {target['name']!r}: unknown bench")
    return data


def _matches(record: Mapping, target: Mapping) -> bool:
    if record["bench"] != target["bench"]:
        return False
    params = record.get("params", {})
    for key, want in target.get("where", {}).items():
        have = params.get(key)
        if isinstance(have, list) and not isinstance(want, list):
            if want not in have:  # a list argument (--num-envs 64 256) holds the value
                return False
        elif have != want:
            return False
    return all(params.get(key) in (None, [], "", {}) for key in target.get("absent", []))


def _row(record: Mapping, where: Mapping) -> Mapping | None:
    for row in record["rows"]:
        if all(row.get(k) == v for k, v in where.items()):
            return row
    return None


def measure(record: Mapping, target: Mapping) -> float | None:
    """The target's number in ``record`` (None if the record lacks its row)."""
    row = _row(record, target.get("row", {}))
    if row is None or row.get(target["metric"]) is None:
        return None
    value = float(row[target["metric"]])
    if "per" in target:
        base = _row(record, target["per"])
        if base is None or not base.get(target["metric"]):
            return None
        value /= float(base[target["metric"]])
    return value * float(target.get("scale", 1.0))


def _met(value: float, target: Mapping) -> bool:
    return value <= target["value"] if target["op"] == "<=" else value >= target["value"]


def _num(value: float, fmt: str) -> str:
    if fmt == "mib":
        return f"{value / _MIB:,.0f}"
    if fmt == "onoff":
        return "on" if value else "off"
    if fmt in ("d", ",d"):
        return format(int(value), fmt)
    return format(value, fmt) if isinstance(value, int | float) else str(value)


def _load(record: Mapping) -> str:
    before, after = record.get("load_before") or [], record.get("load_after") or []
    if not before:
        return "load unknown"
    text = f"load {before[0]:.1f}"
    return text + (f"→{after[0]:.1f}" if after else "")


def _loaded(record: Mapping) -> bool:
    """Whether the machine was busy with other work: a 1-minute load average above
    3/4 of its CPUs before or after the run (a benchmark on one thread adds about 1)."""
    loads = [*(record.get("load_before") or [])[:1], *(record.get("load_after") or [])[:1]]
    return bool(loads) and max(loads) > 0.75 * (record.get("cpus") or 1)


def _when(record: Mapping) -> str:
    commit = f", `{record['commit']}`" if record.get("commit") else ""
    return f"{record['utc']} UTC, {_load(record)}{commit}"


def _command(record: Mapping) -> str:
    """The command without its ``--record FILE``."""
    words = record["command"].split()
    if "--record" in words:
        i = words.index("--record")
        del words[i : i + 2]
    threads = record.get("threads")
    if threads and "--threads" not in words:
        words.insert(1, f"--threads {threads}")
    return " ".join(words)


def _target_lines(records: Sequence[Mapping], targets: Sequence[Mapping]) -> list[str]:
    lines = [
        "| target | latest | when | status | best (when) |",
        "| --- | --- | --- | --- | --- |",
    ]
    notes = []
    for target in targets:
        fmt = target.get("format", ",.2f")
        found = [(rec, measure(rec, target)) for rec in records if _matches(rec, target)]
        found = [(rec, v) for rec, v in found if v is not None]
        bound = f"{target['op'].replace('<=', '≤').replace('>=', '≥')} {_num(target['value'], fmt)}"
        name = f"{target['name']} ({bound})"
        if not found:
            lines.append(f"| {name} | — | no record | not measured | — |")
        else:
            rec, value = found[-1]
            pick = min if target["op"] == "<=" else max
            idle = [(r, v) for r, v in found if not _loaded(r)]  # a loaded best is noise
            best_rec, best = pick(idle or found, key=lambda rv: rv[1])
            status = "**met**" if _met(value, target) else "not met"
            if _loaded(rec):
                status += ", loaded"
            lines.append(
                f"| {name} | {_num(value, fmt)} | {_when(rec)} | {status} | "
                f"{_num(best, fmt)} ({best_rec['utc']}, {_load(best_rec)}) |"
            )
        if target.get("bound"):
            notes.append(f"- **{target['name']}.** {target['bound'].strip()}")
    return lines + (["", "What bounds them, as measured:", ""] + notes if notes else [])


def _runs_lines(records: Sequence[Mapping]) -> list[str]:
    latest: dict[str, Mapping] = {}
    for rec in records:  # file order: a later run of the same command replaces the earlier
        latest.pop(_command(rec), None)
        latest[_command(rec)] = rec
    lines: list[str] = []
    for command, rec in list(reversed(latest.items()))[:LATEST_RUNS]:
        cols = COLUMNS[rec["bench"]]
        lines += ["", f"`{command}` ({_when(rec)}, {rec['seconds']:.0f} s):", ""]
        lines.append("| " + " | ".join(head for _, head, _ in cols) + " |")
        lines.append("|" + " --- |" * len(cols))
        for row in rec["rows"]:
            cells = [_num(row[k], f) if row.get(k) is not None else "—" for k, _, f in cols]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def render(records: Sequence[Mapping], settings: Mapping[str, Any]) -> str:
    """docs/performance.md from the benchmark records and the targets file's contents."""
    lines = [
        "# Performance",
        "",
        "<!-- generated by `stagrl report` from docs/data/bench.jsonl and "
        "docs/data/performance.toml; do not edit by hand -->",
        "",
        settings.get("intro", "").strip(),
        "",
        "## Targets",
        "",
        "Each figure is the latest record of the benchmark that measures it, with when it "
        "ran and the machine's 1-minute load average before→after; *loaded*: above 3/4 of "
        "the CPUs, other work shared the machine, so its absolute speeds are low and its "
        "ratios noisy (a status there is not a verdict). *Best* is the best record, of the "
        "unloaded ones where there are any. A ratio is between rows of the same run.",
        "",
    ]
    lines += _target_lines(records, settings.get("target", []))
    lines += ["", "## Latest runs", "", "The latest record of each benchmark command."]
    lines += _runs_lines(records)
    if settings.get("outro"):
        lines += ["", settings["outro"].strip()]
    return "\n".join(lines).rstrip() + "\n"


def render_files(bench_data: Path, targets: Path) -> str:
    """:func:`render` of the two files (no records yet: an empty list)."""
    records = load_records(bench_data) if bench_data.is_file() else []
    return render(records, load_targets(targets))

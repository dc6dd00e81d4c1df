"""The sweep's tables: ``<table>.csv`` (one row per cell) and ``<table>.md`` (ours beside
the paper's numbers, ``stagrl/data/paper_results.json``) for Tables 2, 3 and 4."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stagrl.config import ScenarioConfig
from stagrl.env.metrics import mean_ci
from stagrl.experiments.evaluate import PAPER_METRICS, TABLE_METRICS, paper_numbers, paper_results
from stagrl.experiments.sweep.files import display
from stagrl.experiments.sweep.plan import (
    OURS_RECIPES,
    OURS_SEEDS,
    TABLE2_RATES,
    TABLE3_AGENTS,
    TABLE3_RATE,
    OursRecipe,
    Row,
    paper_label,
)
from stagrl.utils import atomic_write

# the tables' columns: those of experiments.evaluate.TABLE_METRICS (the paper's three first,
# then the measures deferring work cannot game: completed/arrived, on time)
METRICS = tuple(key for key, _ in TABLE_METRICS)
HEADERS = dict(TABLE_METRICS)
# Table 4 on our recipe: the metrics also shown seed by seed
PER_SEED_METRICS = ("tcr", "completion_rate")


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


# ---------------------------------------------------------------------- CSV
def csv_rows(rows: Iterable[Row], table: str) -> tuple[list[str], list[list[Any]]]:
    """Header and body of ``<table>.csv``: one line per computed cell."""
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
    head += [f"paper_{m}" for m in PAPER_METRICS] + ["checkpoint", "checkpoint_sha256", "seconds"]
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
            line += [num(v["mean"]), num(v["ci95"]), v["n"]]
        line += [num(paper.get(m)) for m in PAPER_METRICS]
        seconds = row.result.get("seconds")
        line += [
            display(c.checkpoint) or "",
            c.checkpoint_sha256 or "",
            "" if seconds is None else f"{seconds:.2f}",
        ]
        body.append(line)
    return head, body


def num(x: float | None) -> str:
    """A CSV number: ``repr`` of the float (exact), empty when missing or not finite."""
    if x is None or not math.isfinite(x):
        return ""
    return repr(float(x))


def _paper_label(row: Row) -> str:
    """The paper's label of a Table 2/3 row (not ours: ``Policy.table_label``; Table 4 rows
    are named by variant, not by policy)."""
    return paper_label(row.name) or ""


def _paper(table: str, row: Row) -> dict[str, float]:
    if table == "table4":
        pr = row.extra.get("paper")
        return {m: float(pr[m]) for m in PAPER_METRICS} if pr else {}
    return paper_numbers(row.name, row.config)


def write_csv(path: Path, head: Sequence[str], body: Sequence[Sequence[Any]]) -> Path:
    def write(fh) -> None:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(head)
        w.writerows(body)

    return atomic_write(path, write)


# ---------------------------------------------------------------------- markdown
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
        f"{name}: `{display(c.checkpoint)}` (sha256 {c.checkpoint_sha256[:16]})"
        for name, c in ck.items()
    )
    return [f"Learned policies ({zero_shot}, argmax actions): {items}."]


def _offline_note(rows: Iterable[Row], episodes: int) -> list[str]:
    short = {r.label: r.cell.episodes for r in rows if r.cell and r.cell.episodes < episodes}
    return [
        f"{label}: OR-Tools planner, first {n} episodes of each cell only "
        "(`--offline-episodes`; docs/studies/14-paper-differences.md)."
        for label, n in short.items()
    ]


def _search_note(rows: Iterable[Row]) -> list[str]:
    """Per planner, how many of each cell's plans the search's time limit stopped (their
    plans depend on the machine's speed) and how many searches they took."""
    cells: dict[str, list[str]] = {}
    for r in rows:
        per = (r.result or {}).get("per_episode", {})
        if "plan_hit_time_limit" not in per:
            continue
        hit, n = int(np.sum(per["plan_hit_time_limit"])), len(per["plan_hit_time_limit"])
        searches = float(np.mean(per.get("plan_searches", [1.0])))
        where = f"N = {r.config.num_agents}, λ = {r.config.arrival_rate:g}"
        cells.setdefault(r.label, []).append(f"{where}: {hit}/{n} ({searches:.2f} searches)")
    return [
        f"{label}: plans whose search stopped at its time limit — {'; '.join(parts)}."
        for label, parts in cells.items()
    ]


def _head(title: str, rows: Sequence[Row], episodes: int, seed: int, command: str) -> list[str]:
    notes = _offline_note(rows, episodes) + _search_note(rows)
    return [
        f"# {title}",
        "",
        *[line for note in notes for line in (note, "")],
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
        "docs/studies/14-paper-differences.md, *Where we differ from the paper*).",
    ]


def _metric_header(first: Sequence[str]) -> list[str]:
    header = list(first)
    for m in METRICS:
        header += [HEADERS[m]] + (["paper"] if m in PAPER_METRICS else [])
    return header


def _metric_cells(row: Row, paper: Mapping[str, float]) -> list[str]:
    line = []
    for m in METRICS:
        line.append(_fmt(_summary(row, m)))
        if m in PAPER_METRICS:
            line.append(f"{paper[m]:.1f}" if m in paper else "—")
    return line


def table2_md(rows: Sequence[Row], episodes: int, seed: int, command: str) -> str:
    out = _head(
        "Table 2: performance under escalating task arrival rates (N = 30)",
        rows,
        episodes,
        seed,
        command,
    )
    out += _learned_note(
        rows,
        "trained at N = 30, λ = 0.6 and evaluated zero-shot at every λ, except the generalist, "
        "trained on N ∈ [20, 60], λ ∈ [0.4, 1.0]",
    )
    t2 = paper_results()["table2"]
    for rate in TABLE2_RATES:
        sub = [r for r in rows if math.isclose(r.config.arrival_rate, rate)]
        published = any(math.isclose(rate, x) for x in t2["arrival_rates"])
        note = "" if published else " (the paper tested it but Table 2 has no column for it)"
        out += ["", f"## λ = {rate:g}{note}", ""]
        body = []
        for r in sub:
            label = r.label if r.reason is None else f"{r.label} — not available"
            body.append([label, *_metric_cells(r, paper_numbers(r.name, r.config))])
        out += _md_table(_metric_header(["allocator"]), body)
    miss = _unavailable(rows)
    if miss:
        out += ["", "Not available:", *miss]
    return "\n".join(out + _footer()) + "\n"


def table3_md(rows: Sequence[Row], episodes: int, seed: int, command: str) -> str:
    out = _head(
        "Table 3: TCR (%) under different fleet sizes (λ = 0.8)", rows, episodes, seed, command
    )
    out += _learned_note(
        rows,
        "the N = 30, λ = 0.6 checkpoints evaluated zero-shot at every N, not retrained per N; "
        "the generalist trained on N ∈ [20, 60], λ ∈ [0.4, 1.0]",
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


def across_seeds(rows: Sequence[Row], metric: str) -> dict[str, float] | None:
    """Mean ± 95 % Student-t CI over training seeds of the rows' per-cell means (each row
    one seed's cell); None when no row has a result."""
    means = [s["mean"] for r in rows if (s := _summary(r, metric)) is not None]
    if not means:
        return None
    mean, half, n = mean_ci(np.asarray(means, dtype=np.float64))
    return {"mean": mean, "ci95": half, "n": n}


def _per_seed(rows: Sequence[Row], metric: str) -> str:
    return " / ".join(
        "—" if (s := _summary(r, metric)) is None else f"{s['mean']:.1f}" for r in rows
    )


def _table4_ours(rows: Sequence[Row], episodes: int, block: OursRecipe) -> list[str]:
    """A block of Table 4 on one recipe of ours: one line per variant, its metrics across
    seeds, and the per-seed TCR and completed/arrived."""
    variants = list(dict.fromkeys(r.extra["variant"] for r in rows))
    header = ["variant", "paper's row", "seeds"]
    for m in METRICS:
        header += [HEADERS[m]] + (["per seed"] if m in PER_SEED_METRICS else [])
    body = []
    for v in variants:
        sub = [r for r in rows if r.extra["variant"] == v]
        done = [r for r in sub if r.result is not None]
        line = [
            v,
            sub[0].extra.get("description", ""),
            ", ".join(str(r.extra["seed"]) for r in done),
        ]
        for m in METRICS:
            line.append(_fmt(across_seeds(done, m)))
            if m in PER_SEED_METRICS:
                line.append(_per_seed(sub, m))
        body.append(line)
    return [
        "",
        f"## On our recipe (`{block.policy}`, {block.recipe}), {len(OURS_SEEDS)} training seeds",
        "",
        "Each variant's numbers: mean ± 95% Student-t CI over its training seeds of the "
        f"seeds' {episodes}-episode means (the CI is across seeds, so it carries the "
        f"training noise); per seed: seed {' / '.join(map(str, OURS_SEEDS))}. no-edges and "
        "no-intent do not apply to this recipe (the relayed flag is an edge feature; the "
        "prior and the claimed-slot mask read the claims).",
        "",
        *_md_table(header, body),
    ]


def table4_md(rows: Sequence[Row], episodes: int, seed: int, command: str) -> str:
    out = _head(
        "Table 4: ablation of the STA-GRL modules (N = 30, λ = 0.6)", rows, episodes, seed, command
    )
    blocks = {b.key: [r for r in rows if r.extra.get("recipe") == b.key] for b in OURS_RECIPES}
    first = [r for r in rows if r.extra.get("recipe") not in blocks]
    if any(blocks.values()):
        out += ["## The first recipe (`stagrl`), one training seed", ""]
    body = []
    for r in first:
        name = r.name if r.reason is None else f"{r.name} — not available"
        body.append(
            [name, r.extra.get("description", ""), *_metric_cells(r, r.extra.get("paper") or {})]
        )
    out += _md_table(_metric_header(["variant", "paper's row"]), body)
    for b in OURS_RECIPES:
        if blocks[b.key]:
            out += _table4_ours(blocks[b.key], episodes, b)
    out += ["", "Checkpoints:"]
    for r in rows:
        if r.cell is not None:
            out.append(
                f"- {r.name}: `{display(r.cell.checkpoint)}` "
                f"(sha256 {r.cell.checkpoint_sha256[:16]})"
            )
        else:
            out.append(f"- {r.name}: not available: {r.reason}")
    return "\n".join(out + _footer()) + "\n"


MARKDOWN = {"table2": table2_md, "table3": table3_md, "table4": table4_md}

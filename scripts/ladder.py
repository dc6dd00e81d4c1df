"""The online-allocator ladder and the share of the online -> clairvoyant gap each closes:
markdown tables on stdout, or (``--write``) the availability block of
docs/studies/04-availability.md.

    stagrl --threads 1 reproduce table2 --policy ... --out results/availability
    python scripts/ladder.py results/availability      # markdown on stdout
    python scripts/ladder.py results/availability --write   # into the study's block

Prints four tables: TCR (mean ± 95 % CI) per allocator and cell; the share of the
``hungarian-dl`` -> clairvoyant gap each allocator closes; each cell's wall time (s, the
sum of its shards' own wall times, as `stagrl reproduce` records it); TCR, ART and ACR
(± 95 % CI) of the availability-aware allocators in every cell.

Reads every cell of ``table2`` and ``table3`` under the results folder (per-episode
metrics, as `stagrl reproduce` writes them). The clairvoyant reference is taken from the
folder when it has that cell, else from the Table 2/3 block of 2026-12-16 in
docs/studies/03-reproduction-2026-12.md (``stagrl reproduce all --offline-episodes 50``:
its first 50 episodes; none when that block is not there). ``--docs DIR`` reads and writes
DIR/studies/ instead. The gap is
measured on the episodes every allocator of the cell ran (the first K, K = the capped
planners' count), so all shares compare the same episodes:
``closed = (TCR_X - TCR_hungarian-dl) / (TCR_clairvoyant - TCR_hungarian-dl)``.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from _common import DOCS, UsageError, parser, rewrite_block, run

LADDER = (
    "greedy",
    "hungarian",
    "greedy-intent",
    "greedy-eta",
    "hungarian-dl",
    "hungarian-eta",
    "rolling-vrptw",
    "clairvoyant",
)
BASE = "hungarian-dl"
# the pages under docs/: the reproduced tables read, and the one whose block --write rewrites
REPRODUCED = "studies/03-reproduction-2026-12.md"
STUDY = "studies/04-availability.md"


def _cells(results: Path, table: str) -> dict[tuple[str, int, float], dict]:
    out = {}
    for path in sorted((results / table / "cells").glob("*.json")):
        data = json.loads(path.read_text())
        if not isinstance(data, dict) or "spec" not in data:
            raise UsageError(f"{path} is not a `stagrl reproduce` cell file (no 'spec')")
        spec = data["spec"]
        key = (spec["policy"], spec["config"]["num_agents"], spec["config"]["arrival_rate"])
        out[key] = data
    return out


def _committed_clairvoyant(docs: Path) -> dict[tuple[int, float], tuple[float, int]]:
    """TCR of the clairvoyant rows of the reproduced Tables 2 and 3 in :data:`REPRODUCED`
    (none when the page or its reproduced block is not there)."""
    path = docs / REPRODUCED
    text = path.read_text() if path.is_file() else ""
    block = text.partition("<!-- reproduce:begin -->")[2].partition("<!-- reproduce:end -->")[0]
    t2, _, t3 = block.partition("## Table 3")
    out: dict[tuple[int, float], tuple[float, int]] = {}
    first = re.search(r"first (\d+) episodes", t2)
    if first is None:
        return out
    episodes = int(first.group(1))
    for part in t2.split("### λ = ")[1:]:
        rate = float(part.split()[0])
        row = re.search(r"^\| clairvoyant\s*\| ([\d.]+)", part, re.M)
        if row is not None:
            out[(30, rate)] = (float(row.group(1)), episodes)
    row = re.search(r"^\| clairvoyant\s*\|(.*)$", t3, re.M)
    values = (
        [float(c.split("±")[0]) for c in row.group(1).split("|")[::2] if "±" in c] if row else []
    )
    for n, v in zip((20, 30, 40, 50, 60), values, strict=False):
        out.setdefault((n, 0.8), (v, episodes))
    return out


def _mean(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.nanmean(x))


def ladder(results: Path, docs: Path = DOCS) -> str:
    committed = _committed_clairvoyant(docs)
    cells = {**_cells(results, "table2"), **_cells(results, "table3")}
    if not cells:
        raise UsageError(f"{results} holds no table2/cells/*.json or table3/cells/*.json")
    scenarios = sorted({(k[1], k[2]) for k in cells}, key=lambda s: (s[0] != 30, s))
    lines = [
        "| N | λ | " + " | ".join(LADDER) + " |",
        "|---|---|" + "---|" * len(LADDER),
    ]
    gaps = [
        "| N | λ | K | hungarian-dl | clairvoyant | gap | "
        + " | ".join(f"{n} closes" for n in LADDER if n not in ("clairvoyant", BASE))
        + " |",
        "|---|---|---|---|---|---|" + "---|" * (len(LADDER) - 2),
    ]
    for n, rate in scenarios:
        row, k, first_k = _ladder_row(cells, committed, n, rate)
        lines.append(f"| {n} | {rate:g} | " + " | ".join(row) + " |")
        if BASE in first_k and "clairvoyant" in first_k:
            gaps.append(_gap_row(first_k, n, rate, k))
    parts = [lines, gaps, _wall_table(cells, scenarios), _metrics_table(cells, scenarios)]
    return "\n\n".join("\n".join(p) for p in parts) + "\n"


def _ladder_row(
    cells: dict, committed: dict, n: int, rate: float
) -> tuple[list[str], int, dict[str, float]]:
    """The TCR cells of scenario (n, rate) in the ladder table, K (the episodes every
    allocator of the cell ran) and each allocator's mean TCR over its first K episodes."""
    row, k = (
        [],
        min(
            len(c["per_episode"]["tcr"]) for (p, nn, r), c in cells.items() if (nn, r) == (n, rate)
        ),
    )
    first_k = {}
    for name in LADDER:
        c = cells.get((name, n, rate))
        if c is None and name == "clairvoyant" and (n, rate) in committed:
            v, ke = committed[(n, rate)]
            row.append(f"{v:.1f} (first {ke}, committed)")
            first_k[name] = v
            k = min(k, ke)
            continue
        if c is None:
            row.append("—")
            continue
        s = c["summary"]["tcr"]
        cnt = len(c["per_episode"]["tcr"])
        note = "" if cnt >= 500 else f" (first {cnt})"
        row.append(f"{s['mean']:.1f} ± {s['ci95']:.2f}{note}")
    for name in LADDER:
        c = cells.get((name, n, rate))
        if c is not None:
            first_k[name] = _mean(c["per_episode"]["tcr"][:k])
    return row, k, first_k


def _gap_row(first_k: dict[str, float], n: int, rate: float, k: int) -> str:
    """The gap-closed table's row of scenario (n, rate)."""
    base, top = first_k[BASE], first_k["clairvoyant"]
    gap = top - base
    shares = []
    for name in LADDER:
        if name in ("clairvoyant", BASE):
            continue
        if name in first_k:
            shares.append(f"{100 * (first_k[name] - base) / gap:+.0f} %")
        else:
            shares.append("—")
    return (
        f"| {n} | {rate:g} | {k} | {base:.1f} | {top:.1f} | {gap:.1f} | "
        + " | ".join(shares)
        + " |"
    )


def _wall_table(cells: dict, scenarios: list) -> list[str]:
    """Each cell's wall time (s) per online allocator."""
    timed = [n for n in LADDER if n != "clairvoyant"]
    walls = [
        "| N | λ | " + " | ".join(timed) + " |",
        "|---|---|" + "---|" * len(timed),
    ]
    for n, rate in scenarios:
        row = []
        for name in timed:
            c = cells.get((name, n, rate))
            if c is None:
                row.append("—")
                continue
            cnt = len(c["per_episode"]["tcr"])
            row.append(f"{c['seconds']:.0f}" + ("" if cnt >= 500 else f" ({cnt} ep.)"))
        walls.append(f"| {n} | {rate:g} | " + " | ".join(row) + " |")
    return walls


def _metrics_table(cells: dict, scenarios: list) -> list[str]:
    """TCR, ART and ACR (± 95 % CI) of the availability-aware allocators in every cell."""
    new = ("greedy-eta", "hungarian-eta", "rolling-vrptw")
    metrics = [
        "| N | λ | allocator | episodes | TCR (%) | ART (s) | ACR (%) |",
        "|---|---|---|---|---|---|---|",
    ]
    for n, rate in scenarios:
        for name in new:
            c = cells.get((name, n, rate))
            if c is None:
                continue
            s = c["summary"]
            vals = [f"{s[m]['mean']:.1f} ± {s[m]['ci95']:.2f}" for m in ("tcr", "art", "acr")]
            cnt = len(c["per_episode"]["tcr"])
            metrics.append(f"| {n} | {rate:g} | {name} | {cnt} | " + " | ".join(vals) + " |")
    return metrics


BEGIN, END = "<!-- availability:begin -->", "<!-- availability:end -->"


def write_block(results: Path, docs: Path = DOCS) -> Path:
    """Rewrite :data:`STUDY` between the availability markers: the folder's Table 2 and
    Table 3 (verbatim, headings demoted two levels) and the three ladder tables."""
    parts = [BEGIN, ""]
    for name in ("table2", "table3"):
        text = (results / f"{name}.md").read_text().strip().splitlines()
        parts += ["##" + line if line.startswith("#") else line for line in text] + [""]
    parts += [
        "### Ladder, gap closed and wall time per cell (`python scripts/ladder.py`)",
        "",
        ladder(results, docs).strip(),
        "",
        END,
    ]
    return rewrite_block(docs / STUDY, BEGIN, END, parts)


def main(argv: Sequence[str] | None = None) -> None:
    p = parser(__file__, __doc__)
    p.add_argument("results", type=Path, nargs="?", default=Path("results"))
    p.add_argument("--write", action="store_true", help=f"rewrite docs/{STUDY}'s block")
    p.add_argument("--docs", type=Path, default=DOCS, help="the docs folder (default docs/)")
    args = p.parse_args(argv)
    if args.write:
        print(f"wrote {write_block(args.results, args.docs)}")
    else:
        print(ladder(args.results, args.docs))


if __name__ == "__main__":
    sys.exit(run(main))

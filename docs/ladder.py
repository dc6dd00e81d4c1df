"""The online-allocator ladder and the share of the online -> clairvoyant gap each closes.

    stagrl --threads 1 reproduce table2 --policy ... --out results/availability
    python docs/ladder.py results/availability      # markdown on stdout
    python docs/ladder.py results/availability --write   # into docs/results.md's block

Prints four tables: TCR (mean ± 95 % CI) per allocator and cell; the share of the
``hungarian-dl`` -> clairvoyant gap each allocator closes; each cell's wall time (s, the
sum of its shards' own wall times, as `stagrl reproduce` records it); TCR, ART and ACR
(± 95 % CI) of the availability-aware allocators in every cell.

Reads every cell of ``table2`` and ``table3`` under the results folder (per-episode
metrics, as `stagrl reproduce` writes them). The clairvoyant reference is taken from the
folder when it has that cell, else from the committed Table 2/3 block of docs/results.md
(``stagrl reproduce all --offline-episodes 50``: its first 50 episodes). The gap is
measured on the episodes every allocator of the cell ran (the first K, K = the capped
planners' count), so all shares compare the same episodes:
``closed = (TCR_X - TCR_hungarian-dl) / (TCR_clairvoyant - TCR_hungarian-dl)``.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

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


def _cells(results: Path, table: str) -> dict[tuple[str, int, float], dict]:
    out = {}
    for path in sorted((results / table / "cells").glob("*.json")):
        data = json.loads(path.read_text())
        spec = data["spec"]
        key = (spec["policy"], spec["config"]["num_agents"], spec["config"]["arrival_rate"])
        out[key] = data
    return out


def _committed_clairvoyant() -> dict[tuple[int, float], tuple[float, int]]:
    """TCR of the clairvoyant rows of docs/results.md's generated Tables 2 and 3."""
    text = (Path(__file__).parent / "results.md").read_text()
    block = text.partition("<!-- reproduce:begin -->")[2].partition("<!-- reproduce:end -->")[0]
    t2, _, t3 = block.partition("## Table 3")
    out = {}
    episodes = int(re.search(r"first (\d+) episodes", t2).group(1))
    for part in t2.split("### λ = ")[1:]:
        rate = float(part.split()[0])
        row = re.search(r"^\| clairvoyant\s*\| ([\d.]+)", part, re.M)
        out[(30, rate)] = (float(row.group(1)), episodes)
    row = re.search(r"^\| clairvoyant\s*\|(.*)$", t3, re.M).group(1)
    values = [float(c.split("±")[0]) for c in row.split("|")[::2] if "±" in c]
    for n, v in zip((20, 30, 40, 50, 60), values, strict=True):
        out.setdefault((n, 0.8), (v, episodes))
    return out


def _mean(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.nanmean(x))


def ladder(results: Path) -> str:
    committed = _committed_clairvoyant()
    cells = {**_cells(results, "table2"), **_cells(results, "table3")}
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
        row, k = (
            [],
            min(
                len(c["per_episode"]["tcr"])
                for (p, nn, r), c in cells.items()
                if (nn, r) == (n, rate)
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
        lines.append(f"| {n} | {rate:g} | " + " | ".join(row) + " |")
        if BASE in first_k and "clairvoyant" in first_k:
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
            gaps.append(
                f"| {n} | {rate:g} | {k} | {base:.1f} | {top:.1f} | {gap:.1f} | "
                + " | ".join(shares)
                + " |"
            )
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
    parts = [lines, gaps, walls, metrics]
    return "\n\n".join("\n".join(p) for p in parts) + "\n"


BEGIN, END = "<!-- availability:begin -->", "<!-- availability:end -->"


def write_block(results: Path) -> None:
    """Rewrite docs/results.md between the availability markers: the folder's Table 2 and
    Table 3 (verbatim, headings demoted two levels) and the three ladder tables."""
    parts = [BEGIN, ""]
    for name in ("table2", "table3"):
        text = (results / f"{name}.md").read_text().strip().splitlines()
        parts += ["##" + line if line.startswith("#") else line for line in text] + [""]
    parts += [
        "### Ladder, gap closed and wall time per cell (`python docs/ladder.py`)",
        "",
        ladder(results).strip(),
        "",
        END,
    ]
    path = Path(__file__).parent / "results.md"
    text = path.read_text()
    head, _, rest = text.partition(BEGIN)
    _, _, tail = rest.partition(END)
    path.write_text(head + "\n".join(parts) + tail)


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--write"]
    folder = Path(args[0] if args else "results")
    if "--write" in sys.argv[1:]:
        write_block(folder)
    else:
        print(ladder(folder))

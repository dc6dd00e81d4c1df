"""docs/results.md from the stored cells (:mod:`stagrl.reports.report`).

:func:`render` is a pure function of the stored cells, the tables' plan
(:mod:`stagrl.experiments.sweep.plan`: which cells each table should have), the paper's
numbers (``stagrl/data/paper_results.json``) and the studies' titles and answers
(``docs/studies/NN-name.md``). Layout: the answer and the leaderboard at N = 30,
lambda = 0.6 in the first 30 lines, then Tables 2, 3 and 4, then one line per study.
"""

from __future__ import annotations

import math
import re
import textwrap
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from stagrl.config import ScenarioConfig
from stagrl.env.metrics import mean_ci
from stagrl.experiments.evaluate import paper_numbers
from stagrl.experiments.sweep.plan import (
    GRIDS,
    OURS_ABLATIONS,
    OURS_RECIPES,
    OURS_SEEDS,
    TABLE4_AGENTS,
    TABLE4_RATE,
    TABLE_ROWS,
    _label,
    _table4_paper_rows,
    cell_key,
    ours_checkpoint,
    paper_label,
)
from stagrl.policies import POLICIES
from stagrl.policies.learned import DEFAULT_CHECKPOINT
from stagrl.reports.report import DEFAULT_DATA, CellData, paired

PRIMARY = (30, 0.6)  # the paper's primary cell: Table 2, N = 30, lambda = 0.6
CEILING = "ceiling"  # an offline plan that knows the future (Policy.offline)
WIDTH = 96  # wrap of the page's paragraphs
FIGURES = ("fig1.png", "fig1-seeds.png", "fig2.png")
PAPER_EPISODES = 500  # per cell, as in the paper (reproduce.DEFAULT_EPISODES)


def _pm(mean: float | None, half: float | None, sign: bool = False) -> str:
    if mean is None or not math.isfinite(mean):
        return "—"
    text = f"{mean:+.1f}" if sign else f"{mean:.1f}"
    return text + (f" ± {half:.2f}" if half is not None and math.isfinite(half) else "")


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(cells) + " |"

    return [line(header), "| " + " | ".join("---" for _ in header) + " |", *map(line, rows)]


def _wrap(text: str) -> list[str]:
    return textwrap.wrap(text, WIDTH, break_on_hyphens=False, break_long_words=False)


def _class(policy: str) -> str:
    """The information class: decentralised (``Policy.mode`` local) or centralised."""
    if policy not in POLICIES:
        return "?"
    return "decentralised" if POLICIES[policy].mode == "local" else "centralised"


def _kind(policy: str) -> str:
    if policy not in POLICIES:
        return "not registered"
    p = POLICIES[policy]
    if p.offline:
        return CEILING
    return "learned" if p.learned else "planner" if p.slow else "rule"


def _mean(c: CellData, metric: str = "tcr") -> float:
    m = c.summary.get(metric, (None,))[0]
    return -math.inf if m is None else m


# ---------------------------------------------------------------------- the leaderboard
def _best_rule(cell: CellData, ranked: Sequence[CellData]) -> CellData | None:
    """The highest-TCR rule of ``cell``'s information class (``ranked``: by TCR)."""
    cls = _class(cell.policy)
    return next((c for c in ranked if _class(c.policy) == cls and _kind(c.policy) == "rule"), None)


def _reference(cell: CellData, ranked: Sequence[CellData]) -> CellData | None:
    """The best rule of ``cell``'s class; for that rule itself, the next rule of its class."""
    best = _best_rule(cell, ranked)
    if best is not cell:
        return best
    same = [c for c in ranked if _class(c.policy) == _class(cell.policy)]
    rest = [c for c in same if c is not cell and _kind(c.policy) == "rule"]
    return rest[0] if rest else None


def _delta(c: CellData, ref: CellData | None, metric: str) -> str:
    if ref is None:
        return "—"
    mean, half, _ = paired(c, ref, metric)
    return _pm(mean, half, sign=True)


def _sentence(c: CellData, ranked: Sequence[CellData], what: str) -> str:
    ref = _reference(c, ranked)
    text = (
        f"{what} `{c.policy}` ({_class(c.policy)} {_kind(c.policy)}): TCR "
        f"{_pm(*c.summary['tcr'][:2])} %, completed/arrived "
        f"{_pm(*c.summary['completion_rate'][:2])} %"
    )
    if ref is not None:
        role = (
            "the next rule of its class"
            if _best_rule(c, ranked) is c
            else ("the best rule of its class")
        )
        text += (
            f"; paired Δ vs `{ref.policy}`, {role}: TCR {_delta(c, ref, 'tcr')}, "
            f"completed/arrived {_delta(c, ref, 'completion_rate')}"
        )
    return text + "."


def answer(cells: Sequence[CellData]) -> list[str]:
    """The page's first paragraph: the best allocators at the primary cell, by how much,
    the paper's number and how to reproduce them (the exact commands are under each table)."""
    ranked = sorted(cells, key=lambda c: -_mean(c))
    online = [c for c in ranked if _kind(c.policy) != CEILING]
    if not online:
        return _wrap(
            "No cell of Table 2 at N = 30, λ = 0.6 in the data yet (`stagrl reproduce table2`, "
            "then `stagrl report --from results`)."
        )
    best = online[0]
    parts = [_sentence(best, ranked, "The best online allocator is")]
    other = [c for c in online if _class(c.policy) != _class(best.policy)]
    if other:
        parts.append(_sentence(other[0], ranked, f"The best {_class(other[0].policy)} one is"))
    learned = [c for c in online if _kind(c.policy) == "learned"]
    if learned and learned[0] not in (best, *other[:1]):
        parts.append(_sentence(learned[0], ranked, "The best learned one is"))
    ceilings = [c for c in ranked if _kind(c.policy) == CEILING]
    if ceilings:
        names = " and ".join(f"`{c.policy}`" for c in ceilings)
        tcrs = " and ".join(f"{_pm(*c.summary['tcr'][:2])} %" for c in ceilings)
        eps = "/".join(dict.fromkeys(str(c.episodes) for c in ceilings))
        one = len(ceilings) == 1
        parts.append(
            f"The ceiling{'' if one else 's'} {names} reach{'es' if one else ''} {tcrs} on "
            f"the first {eps} episodes."
        )
    sta = next((c for c in ranked if c.policy == "stagrl"), None)
    if sta is not None and (paper := paper_numbers("stagrl", _cfg(sta)).get("tcr")) is not None:
        parts.append(f"The paper's STA-GRL: {paper:.1f} (ours, `stagrl`: {_mean(sta):.1f}).")
    parts.append(
        "Reproduce: `stagrl reproduce table2 --out OUT` (the command that made these cells "
        "is under Table 2), then `stagrl report --from OUT` for this page."
    )
    head = "**The answer at N = 30, λ = 0.6.** "
    if (k := _usual(cells)) < PAPER_EPISODES:
        head += f"From {k} episodes per cell (the paper's cells have {PAPER_EPISODES}): "
    return _wrap(head + " ".join(parts))


def _cfg(c: CellData) -> ScenarioConfig:
    return ScenarioConfig(num_agents=c.num_agents, arrival_rate=c.arrival_rate)


LEADERS = 1  # the leaderboard's rows per (class, kind), beside the ceilings and paper rows


def leaderboard(cells: Sequence[CellData]) -> list[str]:
    """The primary scenario's cells ranked by TCR: the best :data:`LEADERS` of each
    (information class, kind), the ceilings and every allocator the paper reports, with
    paired Δ vs the best rule of the same information class (for that rule: vs the next
    rule of its class)."""
    ranked = sorted(cells, key=lambda c: -_mean(c))
    header = ["#", "allocator", "class", "kind", "TCR (%)", "paper", "Δ TCR",
              "completed/arrived (%)", "Δ c/a", "vs", "episodes"]  # fmt: skip
    rows, seen = [], Counter()
    for rank, c in enumerate(ranked, 1):
        ref = _reference(c, ranked)
        paper = paper_numbers(c.policy, _cfg(c)).get("tcr")
        group = (_class(c.policy), _kind(c.policy))
        seen[group] += 1
        if seen[group] > LEADERS and group[1] != CEILING and paper is None:
            continue
        rows.append([
            str(rank), f"`{c.policy}`", _class(c.policy), _kind(c.policy),
            _pm(*c.summary["tcr"][:2]), "—" if paper is None else f"{paper:.1f}",
            _delta(c, ref, "tcr"), _pm(*c.summary["completion_rate"][:2]),
            _delta(c, ref, "completion_rate"), "—" if ref is None else f"`{ref.policy}`",
            str(c.episodes),
        ])  # fmt: skip
    return _md_table(header, rows)


# ---------------------------------------------------------------------- Tables 2 and 3
def _grid_rows(cells: Sequence[CellData], table: str) -> list[str]:
    """The allocators of a grid table: the plan's (``TABLE_ROWS``), then any other
    allocator the data has for it, by name."""
    extra = sorted({c.policy for c in cells if c.table == table} - set(TABLE_ROWS))
    return [*TABLE_ROWS, *extra]


def _row_label(name: str) -> str:
    return (
        _label(name, paper_label(name)).replace(f"({name})", f"(`{name}`)")
        if (paper_label(name) or (name in POLICIES and POLICIES[name].table_label))
        else f"`{name}`"
    )


def _episodes_note(cells: Sequence[CellData], name: str, usual: int) -> str:
    counts = sorted({c.episodes for c in cells if c.policy == name})
    return "" if counts in ([], [usual]) else f" [{'/'.join(map(str, counts))} ep.]"


def _usual(cells: Sequence[CellData]) -> int:
    counts = [c.episodes for c in cells]
    return max(set(counts), key=counts.count) if counts else 0


def _grid(
    cells: Mapping[str, CellData], table: str, names: Sequence[str], fmt: Any
) -> list[list[str]]:
    """One line per allocator with a cell in the data: ``fmt(cell, paper)`` per scenario,
    "missing" where the cell is not in the data (an allocator with none is named in the
    table's *Missing* line instead)."""
    usual = _usual(list(cells.values()))
    rows = []
    for name in names:
        line = [_row_label(name) + _episodes_note(list(cells.values()), name, usual)]
        for n, rate in GRIDS[table]:
            c = cells.get(cell_key(name, n, rate))
            paper = paper_numbers(name, ScenarioConfig(num_agents=n, arrival_rate=rate))
            line.append(fmt(c, paper) if c is not None else "missing")
        if any(x != "missing" for x in line[1:]):
            rows.append(line)
    return rows


def _with_paper(text: str, paper: float | None) -> str:
    return text if paper is None else f"{text} ({paper:.1f})"


def _tcr(c: CellData, paper: Mapping[str, float]) -> str:
    return _with_paper(_pm(*c.summary["tcr"][:2]), paper.get("tcr"))


def _completion_art_acr(c: CellData, paper: Mapping[str, float]) -> str:
    text = f"{_pm(*c.summary['completion_rate'][:2])} · {_pm(c.summary['art'][0], None)} / "
    text += _pm(c.summary["acr"][0], None)
    if "art" in paper:
        text += f" ({paper['art']:.1f} / {paper['acr']:.1f})"
    return text


def _missing(cells: Mapping[str, CellData], table: str) -> list[str]:
    """One clause per planned allocator with cells absent from the data."""
    out = []
    for name in TABLE_ROWS:
        absent = [(n, r) for n, r in GRIDS[table] if cell_key(name, n, r) not in cells]
        if len(absent) == len(GRIDS[table]):
            out.append(f"`{name}` (all)")
        elif absent:
            where = ", ".join(f"{n}" if table == "table3" else f"{r:g}" for n, r in absent)
            out.append(f"`{name}` ({'N' if table == 'table3' else 'λ'} = {where})")
    return out


def _missing_lines(clauses: Sequence[str], absent: int, planned: int) -> list[str]:
    """The planned cells not in the data, by allocator ("(all)": not in the table above)."""
    if not clauses:
        return []
    head = f"Missing (planned, not in the data): {absent} of {planned} cells"
    return [*_wrap(head + ": " + ", ".join(clauses) + "."), ""]


def _grid_missing(cells: Mapping[str, CellData], table: str) -> list[str]:
    planned = [cell_key(name, n, r) for name in TABLE_ROWS for n, r in GRIDS[table]]
    absent = sum(k not in cells for k in planned)
    return _missing_lines(_missing(cells, table), absent, len(planned))


def _table_head(table: str, cells: Sequence[CellData], meta: Mapping[str, Any]) -> list[str]:
    """The command that produced the table's cells, their dates and episodes."""
    if not cells:
        return ["No cell of this table in the data yet.", ""]
    info = meta.get(table, {})
    dates = sorted({c.created_utc[:10] for c in cells if c.created_utc})
    when = (
        ""
        if not dates
        else f", cells written {dates[0]}" + (f" … {dates[-1]}" if dates[-1] != dates[0] else "")
    )
    seeds = sorted({c.seed for c in cells})
    usual = _usual(cells)
    command = info.get("command") or "not recorded (no manifest.json beside the cells)"
    text = (
        f"Command: `{command}`{when}. {usual} episodes per cell from seed "
        f"{', '.join(map(str, seeds))} unless the row says [K ep.] (its first K: the "
        "OR-Tools planners, and rows run with fewer), mean ± 95 % Student-t CI."
    )
    changed = [f"`{c.key}` ({', '.join(f'{k}={v}' for k, v in c.scenario_changes.items())})"
               for c in cells if c.scenario_changes]  # fmt: skip
    if changed:  # a cell off the paper's scenario: no paper number applies to it
        text += " Cells off the paper's scenario: " + ", ".join(changed) + "."
    return [*_wrap(text), ""]


def _learned_note(cells: Sequence[CellData]) -> list[str]:
    ck = {}
    for c in cells:
        if c.checkpoint_sha256:
            ck.setdefault(c.policy, c)
    if not ck:
        return []
    items = ", ".join(f"`{p}` {c.checkpoint_sha256[:8]}" for p, c in sorted(ck.items()))
    return ["", *_wrap(f"Learned rows: argmax actions, checkpoints by sha256: {items}.")]


def table2(data: Mapping[str, Any]) -> list[str]:
    cells = [c for c in data["cells"] if c.table == "table2"]
    by_key = {c.key: c for c in cells}
    names = _grid_rows(cells, "table2")
    head = ["allocator", *(f"λ = {r:g}" for _, r in GRIDS["table2"])]
    out = ["## Table 2: N = 30, λ = 0.4 … 1.0", "", *_table_head("table2", cells, data["tables"])]
    for title, fmt in (
        ("TCR (%), the paper's in parentheses", _tcr),
        (
            "completed/arrived (%) · ART (s) / ACR (%) (means), the paper's ART / ACR in "
            "parentheses",
            _completion_art_acr,
        ),
    ):
        out += [f"{title}:", "", *_md_table(head, _grid(by_key, "table2", names, fmt)), ""]
    out += _grid_missing(by_key, "table2")
    return out + _learned_note(cells)


def table3(data: Mapping[str, Any]) -> list[str]:
    cells = [c for c in data["cells"] if c.table == "table3"]
    by_key = {c.key: c for c in cells}
    names = _grid_rows(cells, "table3")
    head = ["allocator", *(f"N = {n}" for n, _ in GRIDS["table3"])]
    out = ["## Table 3: TCR (%), λ = 0.8, the paper's in parentheses", ""]
    out += _table_head("table3", cells, data["tables"])
    out += [*_md_table(head, _grid(by_key, "table3", names, _tcr)), ""]
    return out + _grid_missing(by_key, "table3")


# ---------------------------------------------------------------------- Table 4
def _table4_plan() -> list[tuple[str, str, list[list[str]]]]:
    """(block, variant, per training seed the cell keys that may hold it): the first
    recipe's variants (one seed), then each recipe of ours over ``OURS_SEEDS``."""
    from stagrl.experiments.train import ABLATIONS

    stem = f"n{TABLE4_AGENTS}-l{TABLE4_RATE:g}"
    rows = [("stagrl", "full", [[f"stagrl-full-{stem}", Path(DEFAULT_CHECKPOINT).stem]])]
    rows += [("stagrl", v, [[f"stagrl-{v}-{stem}"]]) for v in ABLATIONS]
    for recipe in OURS_RECIPES:
        for v in ("full", *OURS_ABLATIONS):
            keys = [[ours_checkpoint(Path(), v, s, recipe.policy).stem] for s in OURS_SEEDS]
            rows.append((recipe.policy, v, keys))
    return rows


def _across(cells: Sequence[CellData], metric: str) -> str:
    """One seed: its mean ± CI over episodes; several: mean ± CI over the seeds' means."""
    if len(cells) == 1:
        return _pm(*cells[0].summary[metric][:2])
    means = [c.summary[metric][0] for c in cells if c.summary[metric][0] is not None]
    if not means:
        return "—"
    mean, half, _ = mean_ci(means)
    return _pm(mean, half)


def table4(data: Mapping[str, Any]) -> list[str]:
    cells = [c for c in data["cells"] if c.table == "table4"]
    by_key = {c.key: c for c in cells}
    paper_row = _table4_paper_rows()
    head = ["allocator", "variant", "paper's row", "seeds", "TCR (%)", "paper",
            "completed/arrived (%)", "ACR (%)", "paper", "TCR per seed"]  # fmt: skip
    rows, missing = [], []
    for policy, variant, seeds in _table4_plan():
        found = [next((by_key[k] for k in keys if k in by_key), None) for keys in seeds]
        have = [c for c in found if c is not None]
        missing += [f"`{keys[0]}`" for keys, c in zip(seeds, found, strict=True) if c is None]
        paper, desc = paper_row(variant)
        per_seed = " / ".join("missing" if c is None else _pm(c.summary["tcr"][0], None)
                              for c in found)  # fmt: skip
        rows.append([
            f"`{policy}`", variant, desc if paper else "—",
            ", ".join(str(i) for i, c in enumerate(found) if c is not None) or "none",
            _across(have, "tcr") if have else "missing",
            f"{paper['tcr']:.1f}" if paper else "—",
            _across(have, "completion_rate") if have else "missing",
            _across(have, "acr") if have else "missing",
            f"{paper['acr']:.1f}" if paper else "—",
            per_seed if len(seeds) > 1 else "",
        ])  # fmt: skip
    out = [
        "## Table 4: ablations, N = 30, λ = 0.6",
        "",
        *_table_head("table4", cells, data["tables"]),
    ]
    out += _wrap(
        "Several training seeds: mean ± 95 % CI over the seeds' means; one: over its episodes."
    )
    out += ["", *_md_table(head, rows), ""]
    return out + _missing_lines(missing, len(missing), sum(len(k) for *_, k in _table4_plan()))


# ---------------------------------------------------------------------- the page
def studies(folder: Path) -> list[str]:
    """One line per study: its title, linked, and the first sentence of its answer."""
    out = []
    for path in sorted(folder.glob("[0-9][0-9]-*.md")):
        lines = path.read_text("utf-8").splitlines()
        title = lines[0].lstrip("# ").strip() if lines else path.stem
        text = "\n".join(lines)
        para = re.search(r"^\*\*Answer\.\*\*\s*(.+?)(?:\n\s*\n|\Z)", text, re.M | re.S)
        # its first sentence: up to a full stop before a capital letter or the end
        first = para and re.match(r"(.+?[.!?])(?=\s+[A-Z]|\s*\Z)", " ".join(para[1].split()))
        tail = f": {first[1]}" if first else ""
        out.append(f"- [{title}](studies/{path.name}){tail}")
    return out


def render(
    data: Mapping[str, Any],
    studies_dir: Path | None = None,
    figures_dir: Path | None = None,
) -> str:
    """The results page (markdown text) from :func:`~stagrl.reports.report.load_data`'s
    data, the study files in ``studies_dir`` and the figures present in ``figures_dir``."""
    primary = [c for c in data["cells"] if c.table == "table2"
               and (c.num_agents, c.arrival_rate) == PRIMARY]  # fmt: skip
    out = [
        "# Results",
        "",
        f"<!-- generated by `stagrl report` from {DEFAULT_DATA}; do not edit by hand -->",
        "",
        *answer(primary),
        "",
        "## Leaderboard: N = 30, λ = 0.6",
        "",
        *_wrap(
            "The best of each class and kind, the ceilings and the paper's rows (all rows: "
            "Table 2; a learned row is its shipped checkpoint, one training seed). Δ: paired "
            "difference (same episodes, mean ± 95 % CI) from the best rule of the same "
            "information class (`vs`; for that rule, the next rule of its class)."
        ),
        "",
        *leaderboard(primary),
        "",
        *table2(data),
        "",
        *table3(data),
        "",
        *table4(data),
    ]
    if studies_dir is not None and (lines := studies(studies_dir)):
        out += ["", "## Findings", "", *lines]
    figures = [f for f in FIGURES if figures_dir is not None and (figures_dir / f).is_file()]
    out += ["", "## How this page is made", ""]
    out += _wrap(
        "`stagrl reproduce … --out OUT` writes the cells; `stagrl report --from OUT` stores "
        f"them in `{DEFAULT_DATA}` and writes this page (tests/test_report.py checks that it "
        "is current). Definitions: docs/scenario.md."
        + (" Figures: " + ", ".join(f"[{f}](figures/{f})" for f in figures) + ".")
        * bool(figures)
    )
    text = "\n".join(out)
    return re.sub(r"\n{3,}", "\n\n", text).rstrip("\n") + "\n"

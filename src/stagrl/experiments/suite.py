"""The scenario suite (``stagrl suite``): the registered allocators on every ``suite/*``
preset (``src/stagrl/data/presets.toml``; docs/scenario.md, *Heterogeneous fleet*, *Lossy
radio*), in one table.

The first row block is the plain primary scenario (``paper-n30-l0.6``), the reference each
feature's cost is read against. Each allocator runs the presets whose features it handles
(``Policy.supports``) on the same episodes (:func:`~stagrl.experiments.evaluate.evaluate`,
seeds ``seed ..``) and is listed as refused, with the first feature it does not handle, on
the others. The table gives TCR, completed/arrived and ACR, each the mean with its 95 %
Student-t CI over the episodes (:func:`~stagrl.env.metrics.summarize`). Battery and no-fly
zones are not features yet, so there is no agents-lost column.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from stagrl.config import ScenarioConfig
from stagrl.experiments.evaluate import EVAL_SEED, _cell, evaluate
from stagrl.policies import POLICIES, default_policies
from stagrl.policies.base import unsupported
from stagrl.presets import load_presets

PREFIX = "suite/"
# the columns: (metric of info["episode"], title)
SUITE_METRICS = (("tcr", "TCR (%)"), ("completion_rate", "completed/arrived (%)"),
                 ("acr", "ACR (%)"))  # fmt: skip


REFERENCE = "paper-n30-l0.6"  # the plain scenario the N = 30 presets add features to


def suite_presets() -> dict[str, ScenarioConfig]:
    """``{name: ScenarioConfig}``: the plain reference (:data:`REFERENCE`, every allocator
    runs it) and the shipped ``suite/*`` presets, in file order."""
    presets = load_presets()
    return {REFERENCE: presets[REFERENCE]} | {
        k: v for k, v in presets.items() if k.startswith(PREFIX)
    }


def suite_policies() -> list[str]:
    """The default allocators of the suite: the default comparison's (those that handle no
    feature of a preset are listed as refused there, at no cost)."""
    return default_policies()


@dataclass
class SuiteRow:
    """One (preset, allocator) cell: its summary, or why it did not run."""

    scenario: str
    policy: str
    refused: str | None = None  # the first feature it does not handle
    summary: dict[str, dict[str, float]] = field(default_factory=dict)
    episodes: int = 0


def run_suite(
    policies: Sequence[str] | None = None,
    episodes: int = 20,
    seed: int = EVAL_SEED,
    num_envs: int = 250,
    progress: bool | str = False,
    presets: dict[str, ScenarioConfig] | None = None,
) -> list[SuiteRow]:
    """Every allocator of ``policies`` (default :func:`suite_policies`) on every preset of
    ``presets`` (default :func:`suite_presets`): one :class:`SuiteRow` each, preset by
    preset, in the order given. A preset without features (the reference) runs only the
    allocators that handle some feature: the others have nothing to compare it with."""
    names = list(dict.fromkeys(policies or suite_policies()))
    unknown = [n for n in names if n not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policy {unknown[0]!r}; known: {', '.join(POLICIES)}")
    rows: list[SuiteRow] = []
    for scenario, config in (presets or suite_presets()).items():
        # a preset without features (the reference): the allocators that handle some feature
        here = names if config.features() else [n for n in names if POLICIES[n].supports]
        runs = [n for n in here if not unsupported(POLICIES[n], config)]
        results = evaluate(runs, config, episodes, seed, num_envs, progress) if runs else {}
        for name in here:
            if name in results:
                r = results[name]
                rows.append(SuiteRow(scenario, name, None, r["summary"], r["episodes"]))
            else:
                rows.append(SuiteRow(scenario, name, unsupported(POLICIES[name], config)[0]))
    return rows


def format_markdown(rows: Sequence[SuiteRow], episodes: int, seed: int) -> str:
    """The suite table in markdown: one row per (preset, allocator) that ran, then per
    preset the allocators it refused, each with the first feature it does not handle."""
    header = ["scenario", "allocator", *(title for _, title in SUITE_METRICS)]
    table = [header]
    refused: dict[str, list[str]] = {}
    for row in rows:
        if row.refused is not None:
            refused.setdefault(row.scenario, []).append(f"{row.policy} ({row.refused})")
            continue
        cells = [_cell(row.summary.get(key), episodes) for key, _ in SUITE_METRICS]
        table.append([row.scenario, row.policy, *cells])
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    out = [
        f"Scenario suite: {episodes} episodes per cell (seeds {seed}..{seed + episodes - 1}), "
        "mean ± 95% CI",
        "",
        line(header),
        "| " + " | ".join("-" * w for w in widths) + " |",
    ]
    out += [line(r) for r in table[1:]]
    if refused:
        out += ["", "Refused (the allocator does not handle the feature named):", ""]
        out += [f"- {scenario}: {', '.join(names)}" for scenario, names in refused.items()]
    return "\n".join(out)


def format_csv(rows: Sequence[SuiteRow]) -> str:
    """The suite table as CSV: per metric its mean, 95 % CI half-width and episode count
    (empty where refused or undefined)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    head = ["scenario", "policy", "status", "episodes"]
    for key, _ in SUITE_METRICS:
        head += [f"{key}_mean", f"{key}_ci95", f"{key}_n"]
    writer.writerow(head)
    for row in rows:
        status = "ran" if row.refused is None else f"refused: {row.refused}"
        out: list[Any] = [row.scenario, row.policy, status, row.episodes]
        for key, _ in SUITE_METRICS:
            s = row.summary.get(key)
            if s is None:
                out += ["", "", ""]
                continue
            out += [_num(s["mean"]), _num(s["ci95"]), s["n"]]
        writer.writerow(out)
    return buf.getvalue()


def _num(x: float) -> str:
    return "" if not math.isfinite(x) else repr(float(x))

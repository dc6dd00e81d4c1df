"""`stagrl report`: docs/results.md is what the stored cells give, byte for byte; cells
are stored exactly (TCR and completed/arrived recomputed from counts); missing cells are
listed, never filled in; bad input is one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stagrl.cli import main
from stagrl.config import ScenarioConfig
from stagrl.env.metrics import mean_ci
from stagrl.experiments.evaluate import EVAL_SEED
from stagrl.experiments.sweep.plan import TABLE_ROWS
from stagrl.policies.learned import repo_root
from stagrl.reports.report import DEFAULT_DATA, DEFAULT_PAGE, load_data
from stagrl.reports.report_page import render

ROOT = repo_root()
QUICK = Path(__file__).parent / "data" / "reproduce_quick_cells.json"


def test_the_page_is_current() -> None:
    data = load_data(ROOT / DEFAULT_DATA)
    page = ROOT / DEFAULT_PAGE
    text = render(data, page.parent / "studies", page.parent / "figures")
    assert text == page.read_text("utf-8"), "docs/results.md is stale: run `stagrl report`"
    lines = text.splitlines()
    assert len(lines) <= 200
    head = "\n".join(lines[:30])  # the answer and the leaderboard come first
    assert "**The answer at N = 30, λ = 0.6.**" in head and "| # | allocator |" in head
    assert "Reproduce: `stagrl" in head


def _write_cell(
    out: Path, table: str, key: str, policy: str, n: int, rate: float, **changes
) -> dict:
    per = json.loads(QUICK.read_text("utf-8"))[f"{table}/{key}"]
    cfg = ScenarioConfig(num_agents=n, arrival_rate=rate, **changes).to_dict()
    spec = {"policy": policy, "config": cfg, "seed": EVAL_SEED, "episodes": len(per["tcr"]),
            "options": {}, "checkpoint_sha256": None}  # fmt: skip
    path = out / table / "cells" / f"{key}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"spec": spec, "key": key, "created_utc": "2026-12-22T10:00:00+00:00",
               "per_episode": per}  # fmt: skip
    path.write_text(json.dumps(payload))
    return per


@pytest.fixture
def results(tmp_path: Path) -> Path:
    out = tmp_path / "results"
    for policy in ("greedy", "cbba", "hungarian", "hungarian-dl"):
        _write_cell(out, "table2", f"{policy}-n30-l0.6", policy, 30, 0.6)
    _write_cell(out, "table3", "greedy-n20-l0.8", "greedy", 20, 0.8, obs_radius=600.0)
    (out / "manifest.json").write_text(
        json.dumps({"artefacts": {"table2": {"run": "stagrl reproduce table2 --quick"}}})
    )
    return out


def test_report_from_cells(results: Path, tmp_path: Path, capsys) -> None:
    data, page = tmp_path / "cells.jsonl", tmp_path / "docs" / "results.md"
    args = ["report", "--data", str(data), "--page", str(page)]
    assert main([*args, "--from", str(results)]) == 0
    stored = load_data(data)
    assert len(stored["cells"]) == 5 and set(stored["tables"]) == {"table2", "table3"}
    ref = json.loads(QUICK.read_text("utf-8"))
    for c in stored["cells"]:  # counts give the per-episode ratios bit for bit
        assert c.per_episode is None
        per = ref[f"{c.table}/{c.key}"]
        assert np.array_equal(c.metric("tcr"), np.array(per["tcr"]), equal_nan=True)
        done, arrived = np.array(per["completed"]), np.array(per["arrived"])
        assert np.array_equal(c.metric("completion_rate"), 100.0 * done / arrived)
    text = page.read_text("utf-8")
    # the leaderboard: cbba is the best decentralised rule here, greedy paired against it
    g, cb = (np.array(ref[f"table2/{p}-n30-l0.6"]["tcr"]) for p in ("greedy", "cbba"))
    mean, half, _ = mean_ci(g - cb)
    row = next(x for x in text.splitlines() if x.startswith("| ") and "| `greedy` |" in x)
    assert f"{mean:+.1f} ± {half:.2f}" in row and "`cbba`" in row
    assert "Command: `stagrl reproduce table2 --quick`" in text
    assert "Command: `not recorded" in text  # table3: no manifest entry
    flat = " ".join(text.split())
    assert "Cells off the paper's scenario: `greedy-n20-l0.8` (obs_radius=600.0)." in flat
    rows = len(TABLE_ROWS)
    assert f"Missing (planned, not in the data): {4 * rows - 4} of {4 * rows} cells" in text
    assert f"{5 * rows - 1} of {5 * rows} cells" in text  # table3: one cell of 5 x rows
    assert "No cell of this table in the data yet." in text  # table4
    assert text.count("missing") > 10 and "nan" not in text.lower()
    # the page from the stored cells alone is the same; --check agrees, then sees an edit
    assert main(args) == 0 and page.read_text("utf-8") == text
    assert main([*args, "--check"]) == 0
    page.write_text(text + "edited\n")
    assert main([*args, "--check"]) == 1
    # a second --from with table3 only keeps table2's cells
    (results / "table2").rename(tmp_path / "t2")
    assert main([*args, "--from", str(results)]) == 0
    assert len(load_data(data)["cells"]) == 5
    capsys.readouterr()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--from", "NOPE"], "no such folder"),
        (["--from", "."], "holds no <table>/cells"),
        (["--data", "NOPE.jsonl"], "no such file"),
        (["--data", "pyproject.toml"], "not a `stagrl report` data file"),
        (["--check", "--from", "."], "takes no --from"),
    ],
)
def test_bad_input_is_one_line(extra, message, tmp_path: Path, capsys) -> None:
    extra = [str(tmp_path / x) if x.startswith("NOPE") else x for x in extra]
    extra = [str(ROOT / x) if x == "pyproject.toml" else x for x in extra]
    rc = main(["report", "--page", str(tmp_path / "r.md"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1


def test_one_line_per_study(tmp_path: Path) -> None:
    from stagrl.reports.report_page import studies

    (tmp_path / "03-x.md").write_text(
        "# 03 — X\n\n**Question.** Q?\n\n**Answer.** It is 81.5, by eq. 3 and\nnot more. "
        "Second sentence.\n\nRest.\n"
    )
    (tmp_path / "04-y.md").write_text("# Y\n\nNo answer here.\n")
    (tmp_path / "notes.md").write_text("# not a study\n")
    assert studies(tmp_path) == [
        "- [03 — X](studies/03-x.md): It is 81.5, by eq. 3 and not more.",
        "- [Y](studies/04-y.md)",
    ]


def test_stored_values_kept_where_counts_do_not_give_them(tmp_path: Path) -> None:
    from stagrl.reports.report import cell_from_file, write_data

    per = _write_cell(tmp_path, "table2", "greedy-n30-l0.6", "greedy", 30, 0.6)
    path = tmp_path / "table2" / "cells" / "greedy-n30-l0.6.json"
    payload = json.loads(path.read_text())
    payload["per_episode"]["tcr"] = [*per["tcr"][:-1], None]  # not what the counts give
    path.write_text(json.dumps(payload))
    cell = cell_from_file("table2", path)
    assert cell.per_episode == {"tcr": [*per["tcr"][:-1], None]}
    write_data({"tables": {}, "cells": [cell]}, tmp_path / "d.jsonl")
    back = load_data(tmp_path / "d.jsonl")["cells"][0]
    got = back.metric("tcr")
    assert np.array_equal(got[:-1], per["tcr"][:-1]) and np.isnan(got[-1])
    assert back == cell


def test_no_cells_is_a_page_of_missing_cells() -> None:
    text = render({"tables": {}, "cells": []})
    assert "No cell of Table 2 at N = 30, λ = 0.6 in the data yet" in " ".join(text.split())
    assert text.count("No cell of this table in the data yet.") == 3
    assert not [x for x in text.splitlines() if x.startswith("|") and "±" in x]  # none filled in


def test_several_folders_make_one_table(tmp_path: Path, capsys) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    _write_cell(a, "table2", "greedy-n30-l0.6", "greedy", 30, 0.6)
    _write_cell(b, "table2", "cbba-n30-l0.6", "cbba", 30, 0.6)
    for folder, run in ((a, "stagrl reproduce table2 --policy greedy"),
                        (b, "stagrl reproduce table2 --policy cbba")):  # fmt: skip
        (folder / "manifest.json").write_text(json.dumps({"artefacts": {"table2": {"run": run}}}))
    data, page = tmp_path / "cells.jsonl", tmp_path / "docs" / "results.md"
    args = ["report", "--data", str(data), "--page", str(page), "--from", str(a), "--from", str(b)]
    assert main(args) == 0
    stored = load_data(data)
    assert sorted(c.policy for c in stored["cells"]) == ["cbba", "greedy"]
    command = stored["tables"]["table2"]["command"]
    assert (
        command == "stagrl reproduce table2 --policy greedy ; stagrl reproduce table2 --policy cbba"
    )
    assert f"Command: `{command}`" in " ".join(page.read_text("utf-8").split())
    capsys.readouterr()

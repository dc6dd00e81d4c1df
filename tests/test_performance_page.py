"""docs/performance.md is what the benchmark records and the targets give, byte for byte;
`stagrl bench --record` appends a record without touching the earlier ones; a target
reads the latest matching record; bad input is one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stagrl.cli import main
from stagrl.policies.learned import repo_root
from stagrl.reports.bench_record import DEFAULT_BENCH_DATA, FORMAT, load_records
from stagrl.reports.performance_page import (
    DEFAULT_PERFORMANCE_PAGE,
    DEFAULT_TARGETS,
    load_targets,
    measure,
    render,
    render_files,
)

ROOT = repo_root()


def test_the_performance_page_is_current() -> None:
    text = render_files(ROOT / DEFAULT_BENCH_DATA, ROOT / DEFAULT_TARGETS)
    page = ROOT / DEFAULT_PERFORMANCE_PAGE
    assert text == page.read_text("utf-8"), "docs/performance.md is stale: run `stagrl report`"
    assert len(text.splitlines()) <= 200


def test_record_appends_and_keeps_earlier_records(tmp_path: Path, capsys) -> None:
    path = tmp_path / "bench.jsonl"
    args = ["bench", "policy", "--policy", "greedy", "--agents", "5", "--repeats", "3"]
    assert main([*args, "--record", str(path)]) == 0
    first = path.read_text("utf-8")
    assert main([*args, "--repeats", "4", "--record", str(path)]) == 0
    assert path.read_text("utf-8").startswith(first)
    records = load_records(path)
    assert [r["params"]["repeats"] for r in records] == [3, 4]
    rec = records[-1]
    assert rec["format"] == FORMAT and rec["bench"] == "policy" and rec["rows"][0]["p50_ms"] > 0
    assert rec["command"].startswith("stagrl bench policy") and "--record" in rec["command"]
    assert "recorded in" in capsys.readouterr().out


def _record(rows: list[dict], utc: str, **params) -> dict:
    return {"format": FORMAT, "bench": "evaluate", "command": "stagrl bench evaluate",
            "utc": utc, "seconds": 1.0, "commit": None, "threads": 1, "load_before": [1.0],
            "load_after": [1.2], "params": params, "rows": rows}  # fmt: skip


def test_targets_read_the_latest_matching_record() -> None:
    target = {"name": "ratio", "bench": "evaluate", "where": {"episodes": 500},
              "row": {"allocator": "a"}, "metric": "ratio", "op": "<=", "value": 3}  # fmt: skip
    old = _record([{"allocator": "a", "ratio": 2.5}], "2026-01-01 00:00", episodes=500)
    new = _record([{"allocator": "a", "ratio": 3.5}], "2026-01-02 00:00", episodes=500)
    other = _record([{"allocator": "a", "ratio": 1.0}], "2026-01-03 00:00", episodes=20)
    assert measure(new, target) == 3.5
    per = {**target, "per": {"allocator": "b"}}
    two = _record([{"allocator": "a", "ratio": 3.0}, {"allocator": "b", "ratio": 1.5}], "x")
    assert measure(two, per) == 2.0
    page = render([old, new, other], {"target": [target]})
    row = next(line for line in page.splitlines() if line.startswith("| ratio"))
    assert "| 3.50 |" in row and "not met" in row and "2.50 (2026-01-01 00:00" in row
    met = render([new, old], {"target": [target]})
    assert "**met**" in next(line for line in met.splitlines() if line.startswith("| ratio"))


@pytest.mark.parametrize(
    "targets, records, message",
    [
        ("[[target]]\nname = 'x'\n", "", "lacks bench, metric, op, value"),
        ("[[target]]\nname='x'\nbench='env'\nmetric='m'\nop='<'\nvalue=1\n", "", "op must"),
        ("x = [", "", "not TOML"),
        ("", "{not json\n", "not JSON"),
        ("", '{"format": "other"}\n', "not a stagrl-bench/1 record"),
    ],
)
def test_bad_input_is_one_line(targets, records, message, tmp_path: Path, capsys) -> None:
    (tmp_path / "performance.toml").write_text(targets)
    (tmp_path / "bench.jsonl").write_text(records)
    rc = main(["report", "--page", str(tmp_path / "r.md"),
               "--targets", str(tmp_path / "performance.toml"),
               "--bench-data", str(tmp_path / "bench.jsonl")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "performance.md").exists()


def test_record_into_a_folder_is_refused(tmp_path: Path, capsys) -> None:
    rc = main(["bench", "policy", "--policy", "greedy", "--record", str(tmp_path)])
    assert rc == 2 and "is a folder" in capsys.readouterr().err


def test_targets_file_loads() -> None:
    settings = load_targets(ROOT / DEFAULT_TARGETS)
    assert len(settings["target"]) >= 10 and json.dumps(settings)

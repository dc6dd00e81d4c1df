"""``stagrl suite``: every allocator runs or refuses each preset, one table (markdown, CSV)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from stagrl import cli
from stagrl.config import ScenarioConfig
from stagrl.experiments import suite
from stagrl.presets import load_presets

TINY = ScenarioConfig(num_agents=4, arrival_rate=0.3, horizon=20)
PRESETS = {
    "plain": TINY,
    "hetero": TINY.replace(num_task_types=2, speed_classes=[[0.5, 25.0, 5.0], [0.5, 15.0, 3.0]]),
    "radio": TINY.replace(radio_loss=0.3, radio_latency=1),
}


def test_shipped_suite_presets() -> None:
    presets = load_presets()
    names = [k for k in presets if k.startswith("suite/")]
    assert names == ["suite/speed-classes", "suite/task-types", "suite/hetero",
                     "suite/radio-lossy", "suite/all", "suite/all-n100"]  # fmt: skip
    assert presets["suite/hetero"].features() == {"speed_classes", "task_types"}
    assert presets["suite/radio-lossy"].features() == {"radio_loss", "radio_latency"}
    every = presets["suite/all"].features()
    assert presets["suite/all-n100"].features() == every and len(every) == 4
    assert list(suite.suite_presets())[0] == suite.REFERENCE


def test_run_suite_runs_or_refuses_each_cell() -> None:
    rows = suite.run_suite(["greedy", "hungarian", "match"], 2, 5, 2, presets=PRESETS)
    cells = {(r.scenario, r.policy): r for r in rows}
    assert len(rows) == 8  # the reference runs only allocators that handle some feature
    assert all(cells[("plain", p)].refused is None for p in ("greedy", "match"))
    assert ("plain", "hungarian") not in cells
    assert cells[("hetero", "hungarian")].refused == "speed_classes"
    assert cells[("radio", "match")].refused == "radio_loss"
    assert cells[("radio", "greedy")].refused is None and cells[("radio", "greedy")].episodes == 2
    md = suite.format_markdown(rows, 2, 5)
    assert "| hetero   | match" in md and "- hetero: hungarian (speed_classes)" in md
    table = list(csv.DictReader(io.StringIO(suite.format_csv(rows))))
    assert len(table) == 8 and table[0]["scenario"] == "plain"
    ran = [r for r in table if r["status"] == "ran"]
    assert all(0 <= float(r["completion_rate_mean"]) <= 100 for r in ran)
    assert {r["status"] for r in table} == {"ran", "refused: speed_classes", "refused: radio_loss"}


def test_cli_suite(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(suite, "suite_presets", lambda: PRESETS)
    argv = ["suite", "--policy", "greedy", "--policy", "cbba", "--episodes", "2", "--num-envs",
            "2", "--no-progress", "--out", str(tmp_path / "s")]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "| radio    | greedy" in out and "- radio: cbba (radio_loss)" in out
    assert (tmp_path / "s" / "suite.md").read_text().startswith("Scenario suite: 2 episodes")
    assert "refused: speed_classes" in (tmp_path / "s" / "suite.csv").read_text()


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["suite", "--episodes", "0"], "--episodes must be > 0"),
        (["suite", "--policy", "nope"], "nope"),
        (["evaluate", "--scenario", "suite/hetero", "--policy", "hungarian", "--episodes", "1"],
         "hungarian does not support the scenario feature speed_classes"),
        (["render", "--scenario", "suite/radio-lossy", "--policy", "match", "--out", "/tmp/x.gif"],
         "match does not support the scenario feature radio_loss"),
    ],
)  # fmt: skip
def test_cli_bad_input_is_one_line(argv, needle, capsys) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_bench_env_features_times_plain_then_on(capsys) -> None:
    from stagrl.benchmarks.bench_features import bench_env_features, without_features

    assert without_features(PRESETS["hetero"]) == TINY
    rows = bench_env_features(PRESETS["hetero"], (2,), 5, print_fn=None)
    assert [r["features"] for r in rows] == [False, True] and rows[1]["ratio"] > 0
    argv = ["bench", "env", "--scenario", "suite/all", "--num-envs", "2", "--steps", "3"]
    assert cli.main(argv) == 0
    assert "E=2: features on keep" in capsys.readouterr().out
    assert cli.main(["bench", "env", "--scenario", "suite/all", "--policy", "cbba"]) == 2

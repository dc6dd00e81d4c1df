"""Smoke tests of the analysis scripts in scripts/: each runs on a tiny input it builds
itself (3 agents, a few steps, two or three episodes) and its output is checked, not
only its exit status; bad input is one ``SCRIPT: error: ...`` line and exit status 2."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

from stagrl.config import ScenarioConfig
from stagrl.experiments.evaluate import EVAL_SEED, evaluate, results_payload, write_json
from stagrl.experiments.sweep.cells import cell_payload
from stagrl.experiments.sweep.plan import Cell
from stagrl.policies.learned import resolve_checkpoint

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
HORIZON = 120  # steps: enough for tasks to finish or expire (a TCR), in under a second
TINY = ["--agents", "3", "--set", f"horizon={HORIZON}"]
TINY_CFG = ScenarioConfig(num_agents=3, horizon=HORIZON)


def load(name: str) -> ModuleType:
    """scripts/NAME.py as a module (its ``_common`` import found beside it)."""
    if str(SCRIPTS) not in sys.path:
        sys.path.insert(0, str(SCRIPTS))
    spec = importlib.util.spec_from_file_location(f"_script_{name}", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def table(text: str) -> dict[str, list[str]]:
    """The body rows of the markdown table(s) in ``text``: first cell -> the other cells."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and not set(cells[0]) <= set("-: "):
            rows[cells[0]] = cells[1:]
    return rows


def tiny_checkpoint(policy_algo: str, path: Path) -> Path:
    """A shipped checkpoint of ``policy_algo`` (its registered default) whose scenario is
    the tiny one: the scripts that take their scenario from the checkpoint run it."""
    from stagrl.policies import POLICIES

    data = torch.load(
        resolve_checkpoint(None, POLICIES[policy_algo].default_checkpoint),
        map_location="cpu",
        weights_only=True,
    )
    data["scenario"] = {**data["scenario"], "num_agents": 3, "horizon": HORIZON}
    torch.save(data, path)
    return path


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("ckpts")
    return {
        "stagrl": tiny_checkpoint("stagrl", tmp / "stagrl.pt"),
        "stagrl-b": tiny_checkpoint("stagrl", tmp / "stagrl-b.pt"),
        "maddpg": tiny_checkpoint("maddpg", tmp / "maddpg.pt"),
    }


def test_every_script_has_a_smoke_test():
    scripts = sorted(p.stem for p in SCRIPTS.glob("*.py") if not p.stem.startswith("_"))
    assert len(scripts) >= 12
    missing = [s for s in scripts if f"test_{s}" not in globals()]
    assert missing == []
    index = (SCRIPTS / "README.md").read_text()
    for name in scripts:  # each says what it makes and the command, and is listed
        doc = load(name).__doc__
        assert f"python scripts/{name}.py" in doc, name
        assert f"| `{name}.py` |" in index, name


def test_availability_diagnostics(capsys):
    load("availability_diagnostics").main(
        [*TINY, "--episodes", "2", "--policy", "greedy-eta", "--policy", "hungarian-eta"]
    )
    out = capsys.readouterr().out
    assert out.splitlines()[0] == "N = 3, λ = 0.6, 2 episodes from 1000000"
    rows = table(out)
    assert set(rows) == {"allocator", "greedy-eta", "hungarian-eta"}
    header, eta, heta = rows["allocator"], rows["greedy-eta"], rows["hungarian-eta"]
    cols = {k: (x, y) for k, x, y in zip(header, eta, heta, strict=True)}
    assert len(cols) == 13
    assert cols["changed %"][0] != "nan" and cols["changed %"][1] == "nan"  # greedy-eta only
    tcr = evaluate(["greedy-eta"], TINY_CFG, 2, progress=False)["greedy-eta"]["summary"]["tcr"]
    assert cols["tcr"][0] == f"{tcr['mean']:.1f}"


def test_conflict_sources(capsys):
    load("conflict_sources").main([*TINY, "--episodes", "2", "--policy", "greedy"])
    rows = table(capsys.readouterr().out)
    cols = dict(zip(rows["policy"], rows["greedy"], strict=True))
    assert len(cols) == 13
    ref = evaluate(["greedy"], TINY_CFG, 2, progress=False)["greedy"]["summary"]
    assert cols["tcr"] == f"{ref['tcr']['mean']:.1f}"
    assert cols["acr"] == f"{ref['acr']['mean']:.1f}"
    heard, unheard = float(cols["conflict_heard"]), float(cols["conflict_unheard"])
    assert heard + unheard in (0.0, 100.0)


def test_departures(capsys, ckpts):
    script = load("departures")
    script.main([str(ckpts["stagrl"]), "--rule", "greedy", "--episodes", "2"])
    out = capsys.readouterr().out
    assert out.startswith(f"{ckpts['stagrl']} against greedy, 2 episodes, seed 2,000,000")
    count = {m[1].strip(): int(m[2]) for m in re.finditer(r"^  (\D+?)\s+(\d+)", out, re.M)}
    assert count["choices"] > 0
    ways = ("actor idle, rule takes a task", "rule idle, actor takes a task")
    ways += ("both take a task, not the same",)
    assert count["differ"] == sum(count.get(w, 0) for w in ways)  # a != r: one of the three
    assert re.search(r"actor: TCR [\d.]+, completed/arrived [\d.]+", out)
    # a rule that reads another observation than the checkpoint's: one line, exit 2
    assert script.run(script.main, [str(ckpts["stagrl"]), "--rule", "greedy-eta"]) == 2
    assert "does not read the observation" in capsys.readouterr().err


@pytest.fixture(scope="module")
def seed_json(ckpts, tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("seeds") / "seeds.json"
    group = f"tiny={ckpts['stagrl']},{ckpts['stagrl-b']}"
    argv = [*TINY, "--group", group, "--rules", "greedy", "--episodes", "2", "--json", str(out)]
    script = load("seed_table")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        script.main(argv)
    return out, printed.getvalue()


def test_seed_table(seed_json):
    path, printed = seed_json
    data = json.loads(path.read_text())
    cell = data["N=3,rate=0.6"]
    assert (cell["episodes"], cell["seed"]) == (2, EVAL_SEED)
    ref = evaluate(["greedy"], TINY_CFG, 2, progress=False)["greedy"]["summary"]["tcr"]
    assert cell["rules"]["greedy"]["tcr"]["mean"] == pytest.approx(ref["mean"])
    seeds = cell["tiny"]["seeds"]
    assert len(seeds) == 2
    across = cell["tiny"]["across_seeds"]["tcr"]
    assert across["mean"] == pytest.approx(np.mean([s["tcr"]["mean"] for s in seeds]))
    rows = table(printed)
    assert set(rows) == {"allocator", "greedy", "tiny (2 seeds)"}
    assert rows["tiny (2 seeds)"][-1] == ", ".join(f"{s['tcr']['mean']:.1f}" for s in seeds)


def test_frontier(seed_json, tmp_path, capsys):
    out = tmp_path / "fig" / "frontier.png"
    load("frontier").main([str(seed_json[0]), "--cell", "N=3,rate=0.6", "--out", str(out)])
    assert capsys.readouterr().out.strip() == f"wrote {out}"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a cell the file does not hold: one line, exit 2
    script = load("frontier")
    assert script.run(script.main, [str(seed_json[0]), "--out", str(tmp_path / "x.png")]) == 2
    assert "has no cell 'N=30,rate=0.6'" in capsys.readouterr().err


def test_idle_share(capsys, ckpts):
    load("idle_share").main(["--episodes", "2", str(ckpts["maddpg"])])
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == [
        f"{ckpts['maddpg']} argmax",
        f"{ckpts['maddpg']} sampled",
    ]
    pattern = r"(\d+) decisions, ([\d.]+) % idle; idle with a legal task in ([\d.]+) % .*TCR"
    for line in lines:
        decisions, share, steps = re.search(pattern, line).groups()
        assert int(decisions) > 0 and 0 <= float(steps) <= float(share) <= 100


def _cell(policy: str, tcr: list[float], seconds: float) -> dict:
    cfg = ScenarioConfig()
    per = {m: np.asarray(tcr) for m in ("tcr", "art", "acr")}
    return cell_payload(Cell(policy, policy, cfg, {}, len(tcr), EVAL_SEED), per, seconds)


def test_ladder(tmp_path, capsys):
    results = tmp_path / "results"
    (results / "table2" / "cells").mkdir(parents=True)
    cells = {
        "hungarian-dl": [70.0, 72.0, 74.0, 76.0],
        "greedy": [60.0, 62.0, 64.0, 66.0],
        "clairvoyant": [80.0, 82.0],  # a capped planner: the first 2 episodes
    }
    for name, tcr in cells.items():
        payload = _cell(name, tcr, 12.0)
        (results / "table2" / "cells" / f"{name}.json").write_text(json.dumps(payload))
    docs = tmp_path / "docs"
    docs.mkdir()
    script = load("ladder")
    script.main([str(results), "--docs", str(docs)])
    lines = capsys.readouterr().out.splitlines()
    # LADDER order; TCR mean ± CI (first K when under 500 episodes)
    assert re.fullmatch(
        r"\| 30 \| 0\.6 \| 63\.0 ± [\d.]+ \(first 4\) \| — \| — \| — \| "
        r"73\.0 ± [\d.]+ \(first 4\) \| — \| — \| 81\.0 ± [\d.]+ \(first 2\) \|",
        lines[2],
    )
    # on the first K = 2 episodes: hungarian-dl 71, clairvoyant 81, greedy 61 closes -100 %
    assert "| 30 | 0.6 | 2 | 71.0 | 81.0 | 10.0 | -100 % | — | — | — | — | — |" in lines
    assert "| 30 | 0.6 | 12 (4 ep.) | — | — | — | 12 (4 ep.) | — | — |" in lines  # wall s
    # --write: the block between the markers, the rest of the page kept
    (results / "table2.md").write_text("# Table 2\n\n| a | b |\n| --- | --- |\n| 1 | 2 |\n")
    (results / "table3.md").write_text("# Table 3\n")
    page = "intro\n<!-- availability:begin -->\nold\n<!-- availability:end -->\nafter\n"
    study = docs / script.STUDY
    study.parent.mkdir(parents=True)
    study.write_text(page)
    script.main([str(results), "--write", "--docs", str(docs)])
    text = study.read_text()
    assert text.startswith("intro\n<!-- availability:begin -->\n\n### Table 2\n")
    assert text.endswith("<!-- availability:end -->\nafter\n") and "old" not in text
    assert "| 30 | 0.6 | 2 | 71.0 | 81.0 | 10.0 | -100 % |" in text
    # an empty folder: one line, exit 2
    assert script.run(script.main, [str(tmp_path / "none")]) == 2
    assert "holds no table2/cells" in capsys.readouterr().err


def test_paired_diff(tmp_path, capsys):
    res = evaluate(["greedy", "hungarian"], TINY_CFG, 3, progress=False)
    path = tmp_path / "r.json"
    write_json(path, results_payload(res, TINY_CFG, 3, EVAL_SEED, 3))
    script = load("paired_diff")
    script.main([str(path), "hungarian", "greedy"])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4
    diff = res["hungarian"]["per_episode"]["tcr"] - res["greedy"]["per_episode"]["tcr"]
    assert lines[0].startswith(f"hungarian - greedy  {'tcr':16s} {diff.mean():+.2f} ± ")
    assert lines[0].endswith("(3 episodes)")
    assert script.run(script.main, [str(path), "hungarian", "cbba"]) == 2
    assert (
        capsys.readouterr().err.strip().endswith("has no policy 'cbba'; it has greedy, hungarian")
    )


def test_private_credit(capsys):
    load("private_credit").main(["--rule", "greedy", "--episodes", "2", "--set", "num_agents=3"])
    out = capsys.readouterr().out
    assert re.match(r"greedy: [1-9]\d* commitments in 2 episodes, TCR [\d.]+ %", out)
    # w_comp / (N w_dist), (w_comp + w_exp) / (N w_dist), w_comp / w_dist at N = 3, w_exp = 3
    for bound in (1667, 6667, 5000):
        assert re.search(rf": {bound} m; commitments beyond it: [\d.]+ %", out), bound


def test_propagation_cache(capsys):
    load("propagation_cache").main(["2", "--set", "num_agents=3", "--set", "horizon=6"])
    lines = capsys.readouterr().out.splitlines()
    assert re.fullmatch(r"collect [\d.]+ CPU s; cache \(3, \d+\)", lines[0])
    assert lines[1].startswith("building the cache ")
    labels = [re.match(r"update (\w+) the cache [\d.]+ CPU s", s).group(1) for s in lines[2:]]
    assert labels == ["without", "with", "without", "with"]


def test_reward_ranking(tmp_path, capsys):
    script = load("reward_ranking")
    argv = ["--episodes", "2", "--set", "num_agents=3", "--set", f"horizon={HORIZON}"]
    script.main([*argv, "--rules", "greedy", "hungarian-dl"])
    rows = table(capsys.readouterr().out)
    assert set(rows) == {"greedy", "hungarian-dl"} and all(len(r) == 4 for r in rows.values())
    ref = evaluate(["greedy"], TINY_CFG, 2, progress=False)["greedy"]["summary"]
    assert rows["greedy"][:2] == [f"{ref['tcr']['mean']:.1f}", f"{ref['return']['mean']:.1f}"]
    script.main([*argv, "--team", "--rules", "greedy"])
    assert len(table(capsys.readouterr().out)["greedy"]) == 4  # TCR, completed, two presets
    head = "| allocator | a | b | c | d |\n| --- | --- | --- | --- | --- |\n"
    (tmp_path / "scenario.md").write_text("text\n\n" + head + "| old | 1 | 2 | 3 | 4 |\n\nend\n")
    script.main([*argv, "--rules", "greedy", "--write", "--docs", str(tmp_path)])
    text = (tmp_path / "scenario.md").read_text()
    assert text.startswith("text\n\n" + head + "| greedy | ") and text.endswith(" |\n\nend\n")
    assert "old" not in text


def test_step_cost(capsys):
    script = load("step_cost")
    digests = []
    for variant in ("default", "default", "relay"):
        script.main(["--steps", "3", "--num-envs", "2", "--repeats", "2", "--variant", variant])
        line = capsys.readouterr().out.strip()
        pattern = rf"{variant}: [\d.]+ ms/step CPU \(lowest [\d.]+\), digest ([0-9a-f]{{16}})"
        digests.append(re.fullmatch(pattern, line).group(1))
    assert digests[0] == digests[1] != digests[2]  # same bits, same digest


@pytest.mark.parametrize(
    "name, argv, message",
    [
        ("availability_diagnostics", ["--policy", "greedy", "--set", "bogus=1"], "bogus"),
        ("conflict_sources", ["--policy", "nope", "--episodes", "1"], "unknown policy 'nope'"),
        ("seed_table", ["--group", "a=/nonexistent.pt"], "/nonexistent.pt not found"),
        ("step_cost", ["--steps", "0"], "must be at least 1"),
        ("idle_share", ["/nonexistent.pt"], "/nonexistent.pt not found"),
        ("reward_ranking", ["--write", "--team"], "not allowed with argument"),
    ],
)
def test_bad_input_is_one_line(name, argv, message, capsys):
    script = load(name)
    assert script.run(script.main, argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"{name}.py: error: ") and message in err


def test_scripts_run_as_commands(tmp_path):
    """``python scripts/NAME.py`` from the repository root finds its helpers."""
    bad = subprocess.run(
        [sys.executable, str(SCRIPTS / "paired_diff.py"), str(tmp_path / "none.json"), "a", "b"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and bad.stderr.startswith("paired_diff.py: error: ")
    assert bad.stderr.count("\n") == 1

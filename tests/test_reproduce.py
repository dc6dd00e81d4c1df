"""`stagrl reproduce`: every artefact of --quick is well formed, cells do not depend on
sharding or on Ray, an interrupted sweep resumes, bad input is one line."""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stagrl.cli import main
from stagrl.experiments import reproduce as rp
from stagrl.experiments.evaluate import EVAL_SEED, paper_results
from stagrl.experiments.sweep import cells as sweep_cells
from stagrl.experiments.sweep.plan import OURS_RECIPES, ours_checkpoint
from stagrl.experiments.train import ABLATIONS
from stagrl.policies import POLICIES, make_policy
from stagrl.policies.learned import DEFAULT_CHECKPOINT, repo_root

PNG = b"\x89PNG\r\n\x1a\n"
CKPT = repo_root() / DEFAULT_CHECKPOINT
needs_ckpt = pytest.mark.skipif(not CKPT.is_file(), reason="no shipped STA-GRL checkpoint")


def _available(name: str) -> bool:
    return name in POLICIES and POLICIES[name].available()


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _cells(out: Path, table: str) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in (out / table / "cells").glob("*.json")}


def _per_episode(out: Path, table: str) -> dict[str, dict]:
    return {k: v["per_episode"] for k, v in _cells(out, table).items()}


def _numbers(path: Path) -> list[dict[str, str]]:
    """A table's CSV rows without the wall times."""
    return [{k: v for k, v in r.items() if k != "seconds"} for r in _rows(path)]


def _quiet(_line: str) -> None:
    pass


# ---------------------------------------------------------------------- --quick, every artefact
@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not CKPT.is_file():
        pytest.skip("no shipped STA-GRL checkpoint")
    out = tmp_path_factory.mktemp("quick") / "results"
    rc = main(["reproduce", "all", "--quick", "--out", str(out), "--workers", "2", "--no-progress"])
    assert rc == 0
    return out


def test_quick_tables_are_well_formed(quick: Path) -> None:
    t2 = _rows(quick / "table2.csv")
    expected = [(n, r) for r in rp.TABLE2_RATES for n, _ in rp.ALLOCATORS if _available(n)]
    assert [(r["policy"], float(r["arrival_rate"])) for r in t2] == expected
    for r in t2:
        assert int(r["episodes"]) == rp.QUICK_EPISODES and int(r["seed_first"]) == EVAL_SEED
        assert math.isfinite(float(r["tcr"])) and 0 <= float(r["tcr"]) <= 100
    ha = {float(r["arrival_rate"]): r["paper_tcr"] for r in t2 if r["policy"] == "hungarian"}
    assert ha == {0.4: "89.5", 0.6: "78.4", 0.8: "65.2", 1.0: ""}  # no lambda = 1.0 column

    t3 = _rows(quick / "table3.csv")
    assert sorted({int(r["num_agents"]) for r in t3}) == list(rp.TABLE3_AGENTS)
    assert all(float(r["arrival_rate"]) == rp.TABLE3_RATE for r in t3)
    stagrl = {int(r["num_agents"]): r for r in t3 if r["policy"] == "stagrl"}
    assert stagrl[60]["paper_tcr"] == "91.2" and stagrl[60]["checkpoint_sha256"]

    t4 = _rows(quick / "table4.csv")
    assert t4[0]["row"] == "full" and t4[0]["paper_tcr"] == "86.8"
    # the full row is the same-budget full checkpoint when shipped, else Table 2's stagrl
    # cell at lambda = 0.6 (evaluated once)
    full = next(r for r in t2 if r["policy"] == "stagrl" and r["arrival_rate"] == "0.6")
    same_budget = repo_root() / "checkpoints" / "stagrl-full-n30-l0.6.pt"
    if same_budget.is_file():
        assert t4[0]["checkpoint_sha256"] == rp.sha256_file(same_budget)
    else:
        assert t4[0]["tcr"] == full["tcr"]

    md2 = (quick / "table2.md").read_text()
    assert "# Table 2" in md2 and "## λ = 1" in md2 and "HA (hungarian)" in md2
    for name, _ in rp.ALLOCATORS:
        if not _available(name):
            assert f"{name}) — not available" in md2 or f"{name} — not available" in md2
    assert "evaluated zero-shot" in (quick / "table3.md").read_text()
    md4 = (quick / "table4.md").read_text()
    for ablation in ABLATIONS:
        present = (CKPT.parent / f"stagrl-{ablation}-n30-l0.6.pt").is_file()
        assert present or f"{ablation} — not available" in md4
    for table in rp.TABLES:
        lines = (quick / f"{table}.md").read_text().splitlines()
        rows = [x for x in lines if x.startswith("|")]
        assert rows and len({x.count("|") for x in rows}) <= 2  # one width per table


# per-episode metrics of every cell of `stagrl reproduce all --quick`, as the code wrote them
# before reproduce.py was split into experiments/sweep/ (JSON floats round-trip exactly); rows
# added to the tables since (stagrl-complete, least-cost-reach; Table 4 on ours-relay-complete) as
# the commits adding them wrote them
REFERENCE = Path(__file__).parent / "data" / "reproduce_quick_cells.json"


def test_quick_cells_equal_the_reference_bit_for_bit(quick: Path) -> None:
    ref = json.loads(REFERENCE.read_text("utf-8"))
    got = {}
    for table in rp.TABLES:
        for key, cell in _cells(quick, table).items():
            # the OR-Tools planners' search stops at a wall-clock time limit, which binds
            # on a loaded machine: their plans depend on its speed (docs of
            # stagrl.policies.clairvoyant), so only the other cells are pinned
            if not POLICIES[cell["spec"]["policy"]].slow:
                got[f"{table}/{key}"] = cell["per_episode"]
    assert len(got) >= 80 and set(got) <= set(ref), sorted(set(got) - set(ref))
    for key, per in got.items():  # metrics added since are not pinned
        assert {m: per.get(m) for m in ref[key]} == ref[key], key


def test_quick_figures_and_manifest(quick: Path) -> None:
    for fig in ("fig1.png", "fig1-seeds.png", "fig2.png"):
        data = (quick / fig).read_bytes()
        assert data[:8] == PNG and len(data) > 10_000
    trace = _rows(quick / "fig2.csv")
    assert len(trace) == rp.FIG2_WINDOW
    values = [float(r[k]) for r in trace for k in ("attention_A", "attention_B") if r[k]]
    assert values and all(0.0 <= v <= 1.0 for v in values)

    manifest = json.loads((quick / "manifest.json").read_text())
    assert manifest["stagrl_version"] and manifest["last_run"]["quick"] is True
    assert manifest["last_run"]["episode_seeds"] == [EVAL_SEED, EVAL_SEED + 3]
    assert manifest["last_run"]["wall_s"] > 0
    assert set(manifest["artefacts"]) == set(rp.TARGETS)
    assert rp.sha256_file(CKPT) in manifest["checkpoints"].values()
    assert "STA-GRL" in manifest["artefacts"]["fig1"]["logs"]
    seeds = manifest["artefacts"]["fig1"]["seeds"]["logs"]  # one log per training seed
    assert len(seeds["STA-GRL, ours, expiry-priced (stagrl-relay)"]) == 3
    assert len(seeds["STA-GRL, ours (stagrl-complete), validation episodes"]) == 3
    # a reference line per set of episodes the logs evaluate: hungarian-dl on those 32
    from stagrl.experiments.evaluate import VALID_SEED, run_episodes

    refs = manifest["artefacts"]["fig1"]["seeds"]["references"]
    cfg = rp.ScenarioConfig(num_agents=30, arrival_rate=0.6)
    for which, first in (("test", EVAL_SEED), ("validation", VALID_SEED)):
        tcr = run_episodes("hungarian-dl", cfg, 32, first, progress=False)["tcr"]
        assert refs[f"hungarian-dl, the same 32 {which} episodes"] == float(np.nanmean(tcr))
    assert manifest["artefacts"]["fig2"]["labels"] == ["Task A", "Task B", "Task C"]


def test_paper_data_maps_every_ablation() -> None:
    names = paper_results()["table4"]["ablation_names"]
    variants = {r["variant"] for r in paper_results()["table4"]["rows"]}
    mapped = {v for k, v in names.items() if k != "note"}
    assert len(mapped) == 4 and mapped <= set(ABLATIONS)  # ours may have more rows
    assert {k for k in names if k != "note"} <= variants


# ---------------------------------------------------------------------- sharding and Ray
@needs_ckpt
def test_cells_do_not_depend_on_shard_size(tmp_path: Path) -> None:
    # a heuristic and the recurrent learner (its GRU state starts afresh in each shard)
    kw = {"episodes": 3, "policies": ["hungarian", "stagrl"], "log": _quiet}
    rp.reproduce(["table2"], tmp_path / "a", shard_size=3, **kw)
    rp.reproduce(["table2"], tmp_path / "b", shard_size=1, **kw)
    for table in ("table2",):
        a, b = _per_episode(tmp_path / "a", table), _per_episode(tmp_path / "b", table)
        assert a and a == b


@needs_ckpt
def test_ray_matches_local(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    kw = {"episodes": 3, "shard_size": 2, "policies": ["greedy", "stagrl"], "log": _quiet}
    rp.reproduce(["table2"], tmp_path / "local", **kw)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:  # the checkpoint travels to the workers by value (cells.run_shard's blob)
        rp.reproduce(["table2"], tmp_path / "ray", ray_address="auto", **kw)
    finally:
        ray.shutdown()
    for table in ("table2",):
        local = _per_episode(tmp_path / "local", table)
        assert local and _per_episode(tmp_path / "ray", table) == local
        assert _numbers(tmp_path / "ray" / f"{table}.csv") == _numbers(
            tmp_path / "local" / f"{table}.csv"
        )


def test_ray_missing_is_one_line(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    rc = main(["reproduce", "table2", "--quick", "--ray", "auto", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "stagrl[ray]" in err
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------- resume
def test_interrupted_sweep_resumes(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    kw = {"episodes": 2, "policies": ["greedy", "hungarian"], "log": _quiet}
    rp.reproduce(["table2"], tmp_path / "clean", **kw)

    out = tmp_path / "interrupted"
    real = rp.run_shard
    calls = []

    def dying(*args, **kwargs):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(sweep_cells, "run_shard", dying)
    with pytest.raises(KeyboardInterrupt):
        rp.reproduce(["table2"], out, **kw)
    assert len(_cells(out, "table2")) == 3 and not (out / "table2.csv").exists()
    assert not list((out / "table2" / "cells").glob(".*.tmp"))  # atomic writes only

    # a corrupt cell file is recomputed, the other finished cells are kept
    first = sorted((out / "table2" / "cells").glob("*.json"))[0]
    first.write_text("{not json")
    calls.clear()
    monkeypatch.setattr(sweep_cells, "run_shard", lambda *a, **k: calls.append(a) or real(*a, **k))
    manifest = rp.reproduce(["table2"], out, **kw)
    assert len(calls) == 8 - 2 and manifest["last_run"]["sweep"]["resumed"] == 2
    assert _per_episode(out, "table2") == _per_episode(tmp_path / "clean", "table2")
    assert _numbers(out / "table2.csv") == _numbers(tmp_path / "clean" / "table2.csv")

    # another episode count is another spec: nothing is reused
    calls.clear()
    manifest = rp.reproduce(["table2"], out, **{**kw, "episodes": 1})
    assert len(calls) == 8 and manifest["last_run"]["sweep"]["resumed"] == 0


# ---------------------------------------------------------------------- Table 4 ablations
@needs_ckpt
def test_table4_uses_the_ablation_checkpoints_present(tmp_path: Path) -> None:
    from stagrl.algorithms import get_algorithm

    data = torch.load(CKPT, map_location="cpu", weights_only=True)
    spec = get_algorithm(data["algo"])
    # the config the reader actually builds (it may fill fields an older checkpoint lacks)
    full = make_policy("stagrl", rp.ScenarioConfig(), checkpoint=str(CKPT)).actor.cfg
    data["actor_config"] = {**full.to_dict(), "edge_features": False}
    actor = spec.make_actor(
        spec.actor_config.from_dict(data["actor_config"]), rp.ScenarioConfig(**data["scenario"])
    )
    data["actor"] = actor.state_dict()
    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    torch.save(data, ckpts / "stagrl-no-edges-n30-l0.6.pt")
    (ckpts / "stagrl-no-gate-n30-l0.6.pt").write_bytes(CKPT.read_bytes())  # not an ablation

    out = tmp_path / "out"
    notices: list[str] = []
    rp.reproduce(["table4"], out, episodes=2, checkpoint_dir=ckpts, log=notices.append)
    rows = {r["row"]: r for r in _rows(out / "table4.csv")}
    assert set(rows) == {"full", "no-edges"}
    assert rows["no-edges"]["paper_tcr"] == "81.2"
    assert rows["no-edges"]["checkpoint_sha256"] != rows["full"]["checkpoint_sha256"]
    md = (out / "table4.md").read_text()
    assert "no-gate — not available" in md and "is not the no-gate ablation" in md
    assert any("zero-padding: not available" in n for n in notices)


OURS_FULL = {  # a block of Table 4 on our recipes: row prefix -> (allocator, its full model)
    r.key: (r.policy, ours_checkpoint(repo_root() / "checkpoints", "full", 0, r.policy))
    for r in OURS_RECIPES
}


@pytest.mark.parametrize("key", sorted(OURS_FULL))
def test_table4_ours_rows_are_summarised_across_seeds(tmp_path: Path, key: str) -> None:
    from stagrl.algorithms import get_algorithm
    from stagrl.env.metrics import mean_ci

    policy, full = OURS_FULL[key]
    if not full.is_file():
        pytest.skip(f"no shipped {policy} checkpoint")
    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    (ckpts / full.name).write_bytes(full.read_bytes())  # the full model, seed 0
    data = torch.load(full, map_location="cpu", weights_only=True)
    spec = get_algorithm(data["algo"])
    base = data["actor_config"]
    for seed in (0, 1):  # no-gate seeds 0 and 1 (fresh weights, seed 1 without the prior)
        data["actor_config"] = {**base, "gate": False}
        if seed:  # and without what needs it
            off = {"prior": 0.0, "prior_reach": 0.0, "prior_flight_weight": 0.0, "commit": False}
            data["actor_config"].update({k: v for k, v in off.items() if k in base})
        torch.manual_seed(seed)
        actor = spec.make_actor(
            spec.actor_config.from_dict(data["actor_config"]),
            rp.ScenarioConfig(**data["scenario"]),
        )
        torch.nn.init.normal_(actor.query.weight, std=float(seed))
        data["actor"], data["seed"] = actor.state_dict(), seed
        torch.save(data, ours_checkpoint(ckpts, "no-gate", seed, policy))

    out = tmp_path / "out"
    notices: list[str] = []
    rp.reproduce(["table4"], out, episodes=2, checkpoint_dir=ckpts, log=notices.append)
    rows = {r["row"]: r for r in _rows(out / "table4.csv")}
    assert {f"{key}-full-s0", f"{key}-no-gate-s0", f"{key}-no-gate-s1"} <= set(rows)
    assert not {f"{key}-full-s1", f"{key}-no-gate-s2", f"{key}-zero-padding-s0"} & set(rows)
    assert {rows[k]["policy"] for k in rows if k.startswith(f"{key}-")} == {policy}
    assert any(f"{key} no-gate: not available: seed 2: no checkpoint" in n for n in notices)
    other = next(k for k in OURS_FULL if k != key)  # the other block has no checkpoint
    assert not any(k.startswith(f"{other}-") for k in rows)

    tcr = [float(rows[f"{key}-no-gate-s{s}"]["tcr"]) for s in (0, 1)]
    mean, half, n = mean_ci(np.array(tcr))
    assert n == 2 and half > 0
    md = (out / "table4.md").read_text()
    assert f"## On our recipe (`{policy}`, " in md
    line = next(x for x in md.splitlines() if x.startswith("| no-gate ") and "| 0, 1 " in x)
    assert f"{mean:.1f} ± {half:.2f}" in line
    assert f"{tcr[0]:.1f} / {tcr[1]:.1f} / —" in line


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["table9"], "invalid choice"),
        (["table2", "--checkpoint", "/no/such/stagrl.pt"], "not found"),
        (["table4", "--checkpoint-dir", "/no/such/folder"], "not a folder"),
        (["table2", "--episodes", "0"], "--episodes must be > 0"),
        (["table2", "--shard-size", "-1"], "--shard-size must be > 0"),
        (["table2", "--seed", "5"], "training uses the seeds below"),
    ],
)
def test_bad_arguments_are_one_line(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "results"
    rc = main(["reproduce", *argv, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("stagrl: error: ") and err.count("\n") == 1
    assert needle in err
    assert not out.exists()


def test_corrupt_checkpoint_and_file_out_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["reproduce", "fig2", "--checkpoint", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "corrupt" in capsys.readouterr().err
    file_out = tmp_path / "file"
    file_out.write_text("")
    assert main(["reproduce", "fig1", "--out", str(file_out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a file" in err


def test_cell_spec_names_the_checkpoint_by_hash() -> None:
    cfg = rp.ScenarioConfig()
    a = rp.Cell("k", "stagrl", cfg, {"checkpoint": "/x/a.pt"}, 4, EVAL_SEED, "/x/a.pt", "ab")
    b = rp.Cell("k", "stagrl", cfg, {"checkpoint": "/y/b.pt"}, 4, EVAL_SEED, "/y/b.pt", "ab")
    c = rp.Cell("k", "stagrl", cfg, {"checkpoint": "/x/a.pt"}, 4, EVAL_SEED, "/x/a.pt", "cd")
    assert a.spec() == b.spec() != c.spec()
    assert np.isclose(a.spec()["config"]["arrival_rate"], 0.6)


def test_policy_option_restricts_the_rows(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    out = tmp_path / "r"
    args = ["reproduce", "table2", "--episodes", "2", "--out", str(out), "--workers", "1"]
    args += ["--policy", "hungarian-eta", "--policy", "greedy-eta", "--no-progress"]
    assert main(args) == 0
    rows = _rows(out / "table2.csv")
    assert [r["policy"] for r in rows] == ["hungarian-eta", "greedy-eta"] * len(rp.TABLE2_RATES)
    capsys.readouterr()
    assert main([*args, "--policy", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("stagrl: error: unknown policy 'nope'") and err.count("\n") == 1


def test_cell_spec_leaves_out_observation_only_options_while_off() -> None:
    from stagrl import ScenarioConfig

    off = rp.Cell("k", "greedy", ScenarioConfig(), {}, 2, EVAL_SEED)
    on = rp.Cell("k", "greedy", ScenarioConfig(service_intent=True), {}, 2, EVAL_SEED)
    assert "service_intent" not in off.spec()["config"]  # cells cached before it stay valid
    assert on.spec()["config"]["service_intent"] is True

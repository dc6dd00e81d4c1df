"""Evaluation loop: seed-determinism across batchings, the paper's numbers, the table."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from stagrl import ScenarioConfig
from stagrl.env.metrics import summarize
from stagrl.experiments.evaluate import (
    EVAL_SEED,
    canonical_json,
    evaluate,
    format_table,
    paper_numbers,
    paper_results,
    results_payload,
    results_sha256,
    run_episodes,
    write_json,
)
from stagrl.policies import default_policies

# Short episodes with short services, so tasks do complete and every metric is defined.
SMALL = ScenarioConfig(
    num_agents=6,
    arrival_rate=0.8,
    horizon=60,
    service_min=5.0,
    service_max=10.0,
    rate_profile="constant",
)


@pytest.mark.parametrize("name", default_policies(experimental=True))
def test_episode_metrics_do_not_depend_on_batching(name: str) -> None:
    one = run_episodes(name, SMALL, episodes=5, seed=11, num_envs=1, progress=False)
    three = run_episodes(name, SMALL, episodes=5, seed=11, num_envs=3, progress=False)
    shifted = run_episodes(name, SMALL, episodes=3, seed=13, num_envs=2, progress=False)
    assert set(one) == set(three) == set(shifted)
    assert one["completed"].sum() > 0
    for key in one:
        assert one[key].shape == (5,)
        np.testing.assert_array_equal(one[key], three[key], err_msg=key)
        np.testing.assert_array_equal(one[key][2:], shifted[key], err_msg=key)


def test_different_seeds_give_different_episodes() -> None:
    a = run_episodes("greedy", SMALL, episodes=3, seed=0, num_envs=3, progress=False)
    b = run_episodes("greedy", SMALL, episodes=3, seed=3, num_envs=3, progress=False)
    assert not np.array_equal(a["arrived"], b["arrived"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"episodes": 0}, "episodes must be a positive integer, got 0"),
        ({"num_envs": 0}, "num_envs must be a positive integer, got 0"),
        ({"seed": -1}, "seed must be a non-negative integer, got -1"),
    ],
)
def test_run_episodes_rejects_bad_counts(kwargs: dict, match: str) -> None:
    args = {"episodes": 2, "seed": 0, "num_envs": 2, **kwargs}
    with pytest.raises(ValueError, match=match):
        run_episodes("greedy", SMALL, progress=False, **args)


def test_evaluate_checks_every_name_before_running() -> None:
    with pytest.raises(ValueError, match="unknown policy 'nope'"):
        evaluate(["greedy", "nope"], SMALL, episodes=1, seed=0, progress=False)


def test_evaluate_summaries_match_per_episode() -> None:
    out = evaluate(["greedy", "greedy"], SMALL, episodes=3, seed=5, num_envs=2, progress=False)
    assert list(out) == ["greedy"]
    result = out["greedy"]
    assert result["summary"] == summarize(result["per_episode"])
    assert result["summary"]["tcr"]["n"] == 3


# ---------------------------------------------------------------------- the paper's numbers
def test_paper_tables_are_consistent() -> None:
    paper = paper_results()
    t2, t3, t4 = paper["table2"], paper["table3"], paper["table4"]
    assert set(paper["allocators"].values()) == set(t2["results"]) == set(t3["results"])
    assert t2["arrival_rates"] == [0.4, 0.6, 0.8] and t2["unpublished_arrival_rates"] == [1.0]
    for name, cells in t2["results"].items():
        assert sorted(cells) == ["0.4", "0.6", "0.8"]
        assert t3["results"][name]["30"] == cells["0.8"]["tcr"]  # Table 3 repeats Table 2
    full = t4["rows"][0]
    assert full["variant"] == "full"
    assert {k: full[k] for k in ("tcr", "art", "acr")} == t2["results"]["stagrl"]["0.6"]
    assert len(t4["rows"]) == 5


def test_paper_numbers_lookup() -> None:
    primary = ScenarioConfig(num_agents=30, arrival_rate=0.6)
    assert paper_numbers("greedy", primary) == {"tcr": 60.5, "art": 32.1, "acr": 24.3}
    assert paper_numbers("hungarian", primary) == {"tcr": 78.4, "art": 22.1, "acr": 0.0}
    assert paper_numbers("stagrl", primary.replace(num_agents=60, arrival_rate=0.8)) == {
        "tcr": 91.2
    }
    assert paper_numbers("greedy", primary.replace(arrival_rate=1.0)) == {}
    assert paper_numbers("hungarian-dl", primary) == {}
    assert paper_numbers("greedy", primary.replace(horizon=100)) == {}
    # reward weights do not change what an allocator does, so the paper still applies
    assert paper_numbers("greedy", primary.replace(w_dist=0.01))["tcr"] == 60.5


def _fake(values: dict[str, list[float]]) -> dict:
    return {"summary": summarize({k: np.asarray(v) for k, v in values.items()})}


def test_table_shows_paper_numbers_for_primary_cell() -> None:
    cfg = ScenarioConfig(num_agents=30, arrival_rate=0.6)
    metrics = {
        "tcr": [70.0, 72.0],
        "art": [30.0, 31.0],
        "acr": [20.0, 22.0],
        "completion_rate": [40.0, 41.0],
        "on_time_rate": [60.0, 61.0],
        "latency": [80.0, 82.0],
        "conflict_steps": [50.0, 52.0],
    }
    results = {"greedy": _fake(metrics), "hungarian": _fake(metrics), "other": _fake(metrics)}
    table = format_table(results, cfg, episodes=2, seed=EVAL_SEED)
    lines = table.splitlines()
    greedy = next(line for line in lines if line.startswith("| greedy "))
    hungarian = next(line for line in lines if line.startswith("| hungarian "))
    other = next(line for line in lines if line.startswith("| other "))
    for number in ("60.5", "32.1", "24.3"):
        assert f"| {number}" in greedy
    for number in ("78.4", "22.1", "0.0"):
        assert f"| {number}" in hungarian
    assert other.count("—") == 3
    assert "71.0 ± " in greedy  # our mean with its CI
    assert "40.5 ± " in greedy and "60.5 ± " in greedy  # completed/arrived, on time
    assert "Table 2" in table and "seeds 1000000..1000001" in table


def test_table_without_published_numbers() -> None:
    metrics = {"tcr": [70.0, math.nan], "art": [30.0, 31.0]}
    table = format_table({"greedy": _fake(metrics)}, ScenarioConfig(arrival_rate=1.0), 2)
    row = next(line for line in table.splitlines() if line.startswith("| greedy "))
    assert "60.5" not in table and "70.0 (n=1)" in row
    assert "no numbers" in table


def test_payload_is_strict_json() -> None:
    cfg = SMALL.replace(horizon=5)  # too short for any task to be resolved: TCR is NaN
    out = evaluate(["greedy"], cfg, episodes=2, seed=0, progress=False)
    payload = results_payload(out, cfg, episodes=2, seed=0, num_envs=250)
    text = json.dumps(payload, allow_nan=False)  # NaN metrics became null
    back = json.loads(text)
    assert back["policies"]["greedy"]["per_episode"]["tcr"] == [None, None]
    assert back["config"]["horizon"] == 5


def test_json_results_are_canonical_and_run_metadata_apart(tmp_path: Path) -> None:
    cfg = SMALL.replace(horizon=20)
    out = evaluate(["greedy"], cfg, episodes=2, seed=0, progress=False)
    a = results_payload(out, cfg, episodes=2, seed=0, num_envs=2, extra={"argv": ["x"]})
    out2 = evaluate(["greedy"], cfg, episodes=2, seed=0, num_envs=1, progress=False)
    b = results_payload(out2, cfg, episodes=2, seed=0, num_envs=2, extra={"argv": ["y"]})
    # the run's own facts (time, seconds, argv) are under "run" alone
    assert set(a["run"]) >= {"created_utc", "seconds", "argv", "results_sha256"}
    assert "created_utc" not in a and "seconds" not in a["policies"]["greedy"]
    assert a["run"]["argv"] != b["run"]["argv"]
    # the rest is the same bytes whatever the batch size, and its sha256 is recorded
    assert canonical_json(a) == canonical_json(b)
    assert a["run"]["results_sha256"] == results_sha256(b)
    assert a["run"]["results_sha256"] == hashlib.sha256(canonical_json(a).encode()).hexdigest()
    write_json(tmp_path / "a.json", a, sort_keys=True)
    back = json.loads((tmp_path / "a.json").read_text())
    assert results_sha256(back) == a["run"]["results_sha256"]  # the file gives it back
    assert back["policy_order"] == ["greedy"]
    changed = results_payload(out, cfg.replace(w_exp=0.25), episodes=2, seed=0, num_envs=2)
    assert results_sha256(changed) != results_sha256(a)  # other inputs, another digest

"""``make demo`` ranks the products only: every allocator it names is registered and not
experimental, and it holds the paper's baselines, the strongest heuristics, the ceiling and
the shipped learner; its planner cap reaches a planner named with --policy; its leaderboard
ranks by TCR with paired differences from the best heuristic."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from stagrl import cli
from stagrl.env.metrics import summarize
from stagrl.experiments.leaderboard import format_leaderboard, paired_difference
from stagrl.policies import POLICIES

MAKEFILE = Path(__file__).resolve().parents[1] / "Makefile"


def _make_var(name: str) -> str:
    text = MAKEFILE.read_text("utf-8").replace("\\\n", " ")
    match = re.search(rf"^{name} \?=(.*)$", text, flags=re.M)
    assert match, name
    return match.group(1)


def test_demo_names_the_products() -> None:
    names = _make_var("DEMO_POLICIES").split()
    assert len(names) == len(set(names)) and names
    for name in names:
        assert name in POLICIES and not POLICIES[name].experimental, name
    paper = {n for n, c in POLICIES.items() if c.paper_label}
    assert paper <= set(names)  # the paper's baselines
    strongest = {"match-cover", "auction-cover", "hungarian-dl", "least-cost-reach"}
    assert strongest | {"clairvoyant", "stagrl-complete"} <= set(names)
    args = _make_var("DEMO_ARGS").split()
    assert "--offline-episodes" in args and "--episodes" in args


def test_offline_episodes_caps_a_named_planner(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["evaluate", "--policy", "clairvoyant", "--policy", "greedy", "--agents", "3",
            "--episodes", "2", "--offline-episodes", "1", "--set", "horizon=5",
            "--no-progress", "--paired", "greedy"]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "clairvoyant: first 1 episodes only" in out and "greedy: first" not in out
    assert "Leaderboard" in out and "Δ vs greedy" in out and "(reference)" in out
    assert cli.main([*argv[:-1], "hungarian"]) == 2
    assert "--paired 'hungarian' is not among" in capsys.readouterr().err


def _result(per: dict[str, list[float]]) -> dict:
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in per.items()}
    return {"per_episode": arrays, "summary": summarize(arrays), "episodes": len(per["tcr"])}


def test_leaderboard_ranks_and_pairs() -> None:
    ref = {"tcr": [70.0, 80.0, 90.0, 60.0], "completion_rate": [40.0, 41.0, 42.0, 43.0]}
    a = {"tcr": [72.0, 81.0, 93.0, 62.0], "completion_rate": [40.5, 41.0, 42.5, 43.0]}
    capped = {"tcr": [99.0, 99.0], "completion_rate": [50.0, math.nan]}  # first 2 episodes
    results = {"ref": _result(ref), "a": _result(a), "capped": _result(capped)}
    per = {k: r["per_episode"] for k, r in results.items()}
    mean, half, n = paired_difference(per["a"], per["ref"], "tcr")
    diff = np.asarray(a["tcr"]) - np.asarray(ref["tcr"])
    assert n == 4 and mean == pytest.approx(diff.mean())
    assert half == pytest.approx(stats.t.ppf(0.975, 3) * diff.std(ddof=1) / 2)
    assert paired_difference(per["capped"], per["ref"], "completion_rate")[::2] == (10.0, 1)
    table = format_leaderboard(results, "ref").splitlines()
    rows = [r.split("|")[1:-1] for r in table[4:]]
    assert [r[1].strip() for r in rows] == ["capped", "a", "ref"]  # by mean TCR
    assert rows[1][3].strip() == f"+{diff.mean():.1f} ± {half:.2f}"
    assert rows[2][3].strip() == "(reference)" and rows[0][-1].strip() == "2"
    with pytest.raises(ValueError, match="not among the evaluated"):
        format_leaderboard(results, "nope")

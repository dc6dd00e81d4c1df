"""``make demo`` ranks the products only: every allocator it names is registered and not
experimental, and it holds the paper's baselines, the strongest heuristics, the ceiling and
the shipped learner; its planner cap reaches a planner named with --policy."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from stagrl import cli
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
    assert {"hungarian-dl", "least-cost-reach", "clairvoyant", "stagrl-complete"} <= set(names)
    args = _make_var("DEMO_ARGS").split()
    assert "--offline-episodes" in args and "--episodes" in args


def test_offline_episodes_caps_a_named_planner(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["evaluate", "--policy", "clairvoyant", "--policy", "greedy", "--agents", "3",
            "--episodes", "2", "--offline-episodes", "1", "--set", "horizon=5",
            "--no-progress"]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "clairvoyant: first 1 episodes only" in out and "greedy: first" not in out

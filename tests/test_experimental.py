"""One allocator set a user can read: the probes and superseded allocators are marked
``experimental``; the default comparison and the tables leave them out, ``--policy NAME``
still runs them and says so."""

from __future__ import annotations

import pytest

from stagrl import cli
from stagrl.experiments.sweep.plan import TABLE_ROWS
from stagrl.policies import POLICIES, default_policies
from stagrl.policies.base import Policy

EXPERIMENTAL = {
    "least-slack",
    "least-slack-yield",
    "least-slack-finish",
    "least-slack-reach",
    "least-cost-reach-retarget",
    "hungarian-dl-commit",
    "stagrl-ours",
    "stagrl-finish",
    "rolling-vrptw",  # superseded by match-cover
}


def test_the_experimental_set() -> None:
    assert {n for n, c in POLICIES.items() if c.experimental} == EXPERIMENTAL
    assert not EXPERIMENTAL & set(default_policies())
    assert not EXPERIMENTAL & set(TABLE_ROWS)
    available = {n for n, c in POLICIES.items() if c.available()}
    assert set(default_policies(experimental=True)) == available
    assert set(default_policies()) == available - EXPERIMENTAL


def test_the_flag_is_not_inherited() -> None:
    class Probe(Policy):
        experimental = True

    class Product(Probe):
        pass

    assert Probe.experimental and not Product.experimental
    # least-cost-reach is a table row although it refines experimental least-slack rules
    assert not POLICIES["least-cost-reach"].experimental


def test_named_experimental_policy_runs_and_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["evaluate", "--policy", "least-slack", "--policy", "greedy", "--agents", "3",
            "--episodes", "2", "--set", "horizon=10", "--no-progress"]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "least-slack: experimental" in out and "greedy: experimental" not in out
    assert cli.main(["evaluate", "--help"]) == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "experimental (probes and superseded allocators, run only when named):" in help_text
    # argparse may wrap a long name at a hyphen: compare without the white space
    listed = "".join(help_text.split("experimental (")[1].split())
    assert "least-cost-reach-retarget," in listed

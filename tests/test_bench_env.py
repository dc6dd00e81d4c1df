"""``stagrl bench env`` with several ``--agents``: the scaled-scenario table."""

from __future__ import annotations

import pytest

from stagrl import cli
from stagrl.benchmarks.bench import bench_env_scale, scaled_config
from stagrl.presets import preset


def test_scaled_config_is_the_preset() -> None:
    assert scaled_config(30) == preset("paper-n30-l0.6")
    assert scaled_config(1000) == preset("scaled-n1000")


def test_scale_rows_have_ratios_to_n30() -> None:
    rows = bench_env_scale([8, 3], steps=3, env_agents=16, policy="greedy", print_fn=None)
    assert [(r["num_agents"], r["relay"]) for r in rows] == [
        (30, False), (30, True), (8, False), (8, True), (3, False), (3, True),
    ]  # fmt: skip
    assert [r["num_envs"] for r in rows] == [1, 1, 2, 2, 5, 5]
    for r in rows:
        ref = rows[int(r["relay"])]["us_per_agent_step"]  # N = 30, same relay setting
        assert r["ratio"] == pytest.approx(r["us_per_agent_step"] / ref)
        assert r["us_per_agent_step"] > 0 and r["peak_rss"] > 0
    with pytest.raises(ValueError, match="agents must be positive"):
        bench_env_scale([0], print_fn=None)


def test_cli_scale_table(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["bench", "env", "--agents", "30", "5", "--steps", "2", "--env-agents", "30"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    lines = out.strip().splitlines()
    assert "least-cost-reach" in lines[0] and len(lines) == 6
    assert lines[2].split()[:3] == ["30", "1", "off"] and lines[3].split()[6] == "1.00"
    assert lines[5].split()[:3] == ["5", "6", "on"]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--agents", "30", "0"], "--agents must be positive"),
        (["--agents", "30", "60", "--env-agents", "0"], "--env-agents must be a positive"),
        (["--agents", "30", "60", "--policy", "nope"], "unknown policy 'nope'"),
        (["--agents", "30", "60", "--rate", "-1"], "arrival_rate must be >= 0"),
    ],
)
def test_cli_scale_errors_are_one_line(capsys, argv, needle) -> None:
    rc = cli.main(["bench", "env", *argv])
    err = capsys.readouterr().err.strip("\n")
    assert rc == 2 and "Traceback" not in err and len(err.split("\n")) == 1, err
    assert needle in err

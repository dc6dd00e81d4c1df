"""The ``stagrl`` command: one-line errors with exit status 2, a small real run, --json."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from stagrl import cli
from stagrl.experiments import evaluate as ev
from stagrl.policies import default_policies

TINY = ["--episodes", "4", "--agents", "5", "--set", "horizon=30", "--no-progress"]


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc: int, err: str, *needles: str) -> None:
    assert rc == 2
    assert "Traceback" not in err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1, err
    assert lines[0].startswith("stagrl: error: ")
    for needle in needles:
        assert needle in lines[0]


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["evaluate", "--policy", "nope"], ["unknown policy 'nope'", "greedy"]),
        (["evaluate", "--agents", "0"], ["num_agents must be a positive integer, got 0"]),
        (["evaluate", "--rate", "-1"], ["arrival_rate must be >= 0, got -1.0"]),
        (["evaluate", "--set", "obs_radius=0"], ["obs_radius must be > 0, got 0"]),
        (["evaluate", "--set", "nosuchfield=1"], ["unknown field(s) ['nosuchfield']"]),
        (["evaluate", "--set", "horizon"], ["--set expects key=value, got 'horizon'"]),
        (["evaluate", "--set", "horizon=1.5"], ["horizon must be a positive integer"]),
        (["evaluate", "--set", "horizon=5", "--set", "horizon=6"], ["given twice"]),
        (["evaluate", "--agents", "4", "--set", "num_agents=5"], ["conflicts"]),
        (["evaluate", "--agents", "x"], ["--agents: invalid int value: 'x'"]),
        (["evaluate", "--episodes", "0"], ["--episodes must be > 0, got 0"]),
        (["evaluate", "--num-envs", "0"], ["--num-envs must be > 0, got 0"]),
        (["evaluate", "--json", "README.md/out.json"], ["README.md is a file, not a folder"]),
        (["evaluate", "--bogus"], ["unrecognized arguments: --bogus"]),
        (["frobnicate"], ["invalid choice: 'frobnicate'"]),
        ([], ["required"]),
        (["bench"], ["required"]),
        (["render", "--policy", "nope", "--out", "x.gif"], ["unknown policy 'nope'"]),
        (["render", "--policy", "greedy"], ["--out"]),
        (["evaluate", "--policy", "greedy", "--policy-opt", "greedy.foo=1"], ["no option 'foo'"]),
        (["evaluate", "--policy", "greedy", "--policy-opt", "cbba.rounds=2"], ["not being"]),
        (["evaluate", "--policy", "cbba", "--policy-opt", "rounds=2"], ["NAME.KEY=VALUE"]),
        (
            ["evaluate", "--policy", "clairvoyant", "--policy-opt", "clairvoyant.time_limit=-1"],
            ["time_limit must be a positive number"],
        ),
        (["evaluate", "--offline-episodes", "0"], ["--offline-episodes must be > 0"]),
    ],
)
def test_bad_input_is_one_line_exit_2(
    capsys: pytest.CaptureFixture[str], argv: list[str], needles: list[str]
) -> None:
    rc, out, err = run(capsys, *argv)
    assert out == ""
    assert_one_line_error(rc, err, *needles)


def test_help_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run(capsys, "evaluate", "--help")
    assert rc == 0
    assert "--set" in out and "obs_radius" in out  # field docs double as help


def test_parse_value() -> None:
    assert cli.parse_value("None") is None
    assert cli.parse_value("null") is None
    assert cli.parse_value("true") is True
    assert cli.parse_value("False") is False
    assert cli.parse_value("30") == 30 and isinstance(cli.parse_value("30"), int)
    assert cli.parse_value("1e-4") == 1e-4
    assert cli.parse_value("constant") == "constant"
    assert cli.parse_set(["max_obs_tasks=none", "rate_profile=constant"]) == {
        "max_obs_tasks": None,
        "rate_profile": "constant",
    }


def test_tiny_evaluate_writes_json(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "out.json"
    rc, out, err = run(capsys, "evaluate", "--policy", "greedy", *TINY, "--json", str(path))
    assert rc == 0, err
    assert "| greedy " in out and "TCR (%)" in out and f"wrote {path}" in out
    data = json.loads(path.read_text())
    for key in ("stagrl_version", "config", "seed", "episodes", "num_envs", "policies"):
        assert key in data
    assert data["episodes"] == 4 and data["seed"] == ev.EVAL_SEED
    assert data["config"]["num_agents"] == 5 and data["config"]["horizon"] == 30
    assert list(data["policies"]) == ["greedy"]
    greedy = data["policies"]["greedy"]
    assert {"tcr", "art", "acr", "latency", "conflict_steps"} <= set(greedy["per_episode"])
    assert all(len(v) == 4 for v in greedy["per_episode"].values())
    assert greedy["summary"]["acr"]["n"] == 4
    assert greedy["paper"] is None  # N = 5 is not in the paper
    assert not [p for p in tmp_path.iterdir() if p.name != "out.json"]  # no temp file left


def test_policy_opt_reaches_the_constructor(capsys: pytest.CaptureFixture[str]) -> None:
    tiny = ["--episodes", "2", "--agents", "3", "--set", "horizon=5", "--no-progress"]
    rc, out, err = run(
        capsys, "evaluate", "--policy", "hungarian", "--policy-opt", "hungarian.interval=3", *tiny
    )
    assert rc == 0, err
    assert cli.parse_policy_opts(["hungarian.interval=3"], ["hungarian"]) == {
        "hungarian": {"interval": 3}
    }


def test_default_is_every_registered_policy(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path = tmp_path / "all.json"
    rc, _, err = run(
        capsys,
        "evaluate",
        "--episodes",
        "2",
        "--agents",
        "3",
        "--set",
        "horizon=5",
        "--no-progress",
        "--json",
        str(path),
    )
    assert rc == 0, err
    assert json.loads(path.read_text())["policy_order"] == default_policies()


def test_failed_run_keeps_existing_json(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "out.json"
    path.write_text("old\n")
    rc, _, err = run(capsys, "evaluate", *TINY, "--agents", "0", "--json", str(path))
    assert_one_line_error(rc, err)
    rc, _, err = run(capsys, "evaluate", "--policy", "nope", *TINY, "--json", str(path))
    assert_one_line_error(rc, err)
    assert path.read_text() == "old\n"


def test_write_failure_keeps_existing_json(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "out.json"
    path.write_text("old\n")

    def broken_replace(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    rc, _, err = run(capsys, "evaluate", "--policy", "greedy", *TINY, "--json", str(path))
    assert_one_line_error(rc, err, "cannot write --json", "disk full")
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]  # temp file removed


def test_bench_env_runs(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run(
        capsys, "bench", "env", "--num-envs", "1", "2", "--steps", "3", "--agents", "3"
    )
    assert rc == 0, err
    assert "agent-steps/s" in out and len(out.strip().splitlines()) == 4


def test_bench_env_torchrl_line(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run(
        capsys, "bench", "env", "--num-envs", "2", "--steps", "3", "--agents", "3", "--torchrl"
    )
    assert rc == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 4 and lines[2].split()[:2] == ["SwarmEnv", "2"]
    assert lines[3].split()[:2] == ["torchrl", "2"]


def test_console_script_error_is_one_line() -> None:
    exe = shutil.which("stagrl", path=str(Path(sys.executable).parent)) or shutil.which("stagrl")
    if exe is None:
        pytest.skip("stagrl console script not installed")
    proc = subprocess.run(
        [exe, "evaluate", "--policy", "nope"], capture_output=True, text=True, timeout=120
    )
    assert proc.stdout == ""
    assert_one_line_error(proc.returncode, proc.stderr, "unknown policy 'nope'")


def test_render_writes_gif(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    pytest.importorskip("stagrl.env.render")
    out_path = tmp_path / "episode.gif"
    rc, out, err = run(
        capsys,
        "render",
        "--policy",
        "greedy",
        "--out",
        str(out_path),
        "--agents",
        "3",
        "--steps",
        "3",
        "--no-progress",
    )
    assert rc == 0, err
    assert out_path.stat().st_size > 0 and f"wrote {out_path}" in out


def test_checkpoint_options(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rc, _, err = run(capsys, "evaluate", *TINY, "--policy", "greedy", "--checkpoint", "x.pt")
    assert rc == 2 and "learned policy" in err and len(err.strip().splitlines()) == 1
    missing = tmp_path / "none.pt"
    rc, _, err = run(capsys, "evaluate", *TINY, "--policy", "stagrl", "--checkpoint", str(missing))
    assert rc == 2 and "not found" in err and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    rc, _, err = run(capsys, "evaluate", *TINY, "--policy", "stagrl", "--checkpoint", str(bad))
    assert rc == 2 and "corrupt" in err and len(err.strip().splitlines()) == 1


def test_bench_policy_runs(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run(
        capsys, "bench", "policy", "--policy", "greedy", "--agents", "4", "--repeats", "3"
    )
    assert rc == 0, err
    assert "p50" in out
    rc, _, err = run(capsys, "bench", "policy", "--policy", "nope")
    assert rc == 2 and len(err.strip().splitlines()) == 1


def test_bench_train_runs(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--threads", "1", "bench", "train", "stagrl", "--num-envs", "2", "--agents", "3",
            "--iterations", "1", "--set", "epochs=1"]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "agent-steps/s" in out and "rollout" in out and "simulator" in out
    assert cli.main(["bench", "train", "nope"]) == 2


def test_train_recipe_then_model_overrides_reach_the_run(tmp_path: Path) -> None:
    # --recipe ours sets the residual prior, the slack inputs and the team reward;
    # --actor / --critic / --ppo override single fields after it; config.json records them
    out = tmp_path / "run"
    argv = ["--threads", "1", "train", "stagrl", "--recipe", "ours", "--agents", "4",
            "--set", "horizon=40", "--num-envs", "2", "--iterations", "1", "--eval-every", "0",
            "--actor", "prior=1.5", "--critic", "time_to_go=false", "--ppo", "bc_iterations=1",
            "--no-progress", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["actor_config"]["prior"] == 1.5 and config["actor_config"]["slack"] is True
    assert config["critic_config"]["time_to_go"] is False
    assert config["critic_config"]["choice"] is True
    assert config["scenario"]["reward"] == "team" and config["scenario"]["w_exp"] == 3.0
    assert config["ppo"]["bc_iterations"] == 1 and config["ppo"]["lr"] == 3e-3

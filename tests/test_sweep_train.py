"""``stagrl sweep train``: one run's seeds as processes, resumed by rerunning the command."""

import subprocess
import sys

import pytest
import torch

from stagrl.experiments.seed_sweep import seed_command, sweep_train

TINY = ["stagrl", "--agents", "3", "--set", "horizon=10", "--num-envs", "2", "--eval-every", "0"]


def _iteration(folder) -> int:
    return torch.load(folder / "checkpoint.pt", weights_only=False)["iteration"]


def test_sweep_trains_each_seed_and_a_rerun_resumes(tmp_path) -> None:
    status = sweep_train([*TINY, "--iterations", "1"], [0, 1], tmp_path, workers=2,
                         log=lambda _: None)  # fmt: skip
    assert status == {0: 0, 1: 0}
    assert [_iteration(tmp_path / f"seed-{s}") for s in (0, 1)] == [1, 1]
    assert "--resume" in seed_command(TINY, 0, tmp_path)
    status = sweep_train([*TINY, "--iterations", "2"], [0, 1], tmp_path, workers=1,
                         log=lambda _: None)  # fmt: skip
    assert status == {0: 0, 1: 0}
    assert [_iteration(tmp_path / f"seed-{s}") for s in (0, 1)] == [2, 2]
    # the seeds differ: each trained with its own seed
    a, b = (torch.load(tmp_path / f"seed-{s}" / "checkpoint.pt", weights_only=False)
            for s in (0, 1))  # fmt: skip
    assert (a["seed"], b["seed"]) == (0, 1)


@pytest.mark.parametrize("extra", [["--seed", "3"], ["--out", "x"], ["--resume"], ["--bogus"]])
def test_sweep_refuses_bad_train_arguments_in_one_line(tmp_path, extra) -> None:
    cmd = [sys.executable, "-m", "stagrl.cli", "sweep", "train", "--seeds", "0", "--out",
           str(tmp_path / "sw"), "--", *TINY, "--iterations", "1", *extra]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "sw" / "seed-0" / "checkpoint.pt").exists()

"""The error contract, through the real command in subprocesses: every bad input a user
can give is one ``stagrl: error: ...`` line on stderr naming the flag or file, exit 2,
and nothing left behind; output paths are checked before any work; a ``reproduce``
parent killed with SIGKILL leaves no worker; stale temps of atomic writes go on start."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stagrl import outputs
from stagrl.config import ScenarioConfig
from stagrl.limits import check_evaluation, env_bytes, task_slots
from stagrl.utils import atomic_write

ENV = {**os.environ, "STAGRL_MAX_MEMORY_GB": "8"}  # the same limit on every machine
TINY = ["--agents", "3", "--set", "horizon=10"]


def stagrl(*argv: str, cwd: Path | None = None, env: dict | None = None):
    return subprocess.run(
        [sys.executable, "-m", "stagrl.cli", *argv], capture_output=True, text=True,
        cwd=cwd, env=env or ENV, timeout=300,
    )  # fmt: skip


# (argv, text the one line must hold); {tmp} is a fresh folder, {file} a file in it
BAD_INPUTS = [
    # output paths that cannot be written: refused before any work
    (["train", "stagrl", "--out", "/proc/x", "--iterations", "1"], "--out /proc/x"),
    (["train", "stagrl", "--out", "/sys/x", "--iterations", "1"], "--out /sys/x"),
    (["train", "stagrl", "--out", "{file}/sub", "--iterations", "1"], "is a file, not a folder"),
    (["plot", "training", "checkpoints", "--out", "/proc/x.png"], "--out /proc/x.png"),
    (["reproduce", "table4", "--quick", "--out", "/proc/rp"], "--out /proc/rp"),
    (["render", "--policy", "greedy", "--out", "/proc/x.gif"], "--out /proc/x.gif"),
    (["evaluate", "--policy", "greedy", "--episodes", "1", "--json", "/proc/x.json"],
     "--json /proc/x.json"),
    (["evaluate", "--policy", "greedy", "--episodes", "1", "--json", "{file}/x.json"],
     "is a file, not a folder"),
    # sizes that cannot fit or finish: refused from the estimate, before allocating
    (["evaluate", "--policy", "greedy", "--rate", "1e9", "--episodes", "1"], "lower --rate"),
    (["evaluate", "--policy", "greedy", "--set", "horizon=1000000000", "--episodes", "1"],
     "lower --rate or horizon"),
    (["evaluate", "--policy", "greedy", "--agents", "100000", "--episodes", "1"],
     "lower --agents"),
    (["evaluate", "--policy", "greedy", "--episodes", "1000000000"], "--episodes"),
    (["train", "stagrl", "--ppo", "num_envs=100000", "--out", "{tmp}/run", "--iterations", "1"],
     "lower --num-envs"),
    (["bench", "env", "--num-envs", "100000000"], "lower --num-envs"),
    (["bench", "policy", "--agents", "100000"], "lower --agents"),
    # flags named, not internals
    (["plot", "training", "checkpoints", "--out", "{tmp}/p.png", "--reference", "hungarian=abc"],
     "--reference hungarian=abc"),
    (["train", "mappo", "--ablation", "no-gate", "--out", "{tmp}/run", "--iterations", "1"],
     "--ablation no-gate does not apply to mappo"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1", "--checkpoint-minutes", "0"],
     "--checkpoint-minutes must be > 0"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1", "--eval-every", "-1"],
     "--eval-every must be >= 0"),
    (["train", "stagrl", "--out", "{tmp}/run", "--minutes", "-1"], "--minutes must be > 0"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1", "--allow-empty-replay"],
     "--allow-empty-replay applies to maddpg"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1", "--resume"],
     "checkpoint.pt not found"),
    (["evaluate", "--policy", "greedy", "--num-envs", "0"], "--num-envs must be > 0"),
    (["evaluate", "--policy", "stagrl", "--checkpoint", "{tmp}/none.pt", "--episodes", "1"],
     "none.pt not found"),
    (["reproduce", "table2", "--episodes", "0"], "--episodes must be > 0"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1", "--actor", "nope=1"],
     "unknown field(s) ['nope']"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1", "--actor", "prior=-1"],
     "prior must be a number in [0, 1000)"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1", "--recipe", "paper",
      "--actor", "prior=1"], "prior needs intent"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1", "--recipe", "nope"],
     "unknown recipe 'nope'"),
]  # fmt: skip


@pytest.mark.parametrize("argv,match", BAD_INPUTS, ids=[" ".join(a[:3]) for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, argv: list[str], match: str) -> None:
    (tmp_path / "afile").write_text("")
    fill = {"tmp": str(tmp_path), "file": str(tmp_path / "afile")}
    res = stagrl(*(a.format(**fill) for a in argv))
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stagrl: error: "), res.stderr[-2000:]
    assert match.format(**fill) in lines[0]
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "run").exists()  # nothing half-written


def test_memory_limit_variable_is_checked() -> None:
    res = stagrl("evaluate", "--policy", "greedy", "--episodes", "1",
                 env={**os.environ, "STAGRL_MAX_MEMORY_GB": "abc"})  # fmt: skip
    assert res.returncode == 2
    assert res.stderr.strip() == (
        "stagrl: error: STAGRL_MAX_MEMORY_GB must be a number of GiB > 0, got 'abc'"
    )


def test_memory_estimate_grows_with_each_size_and_gives_the_flag() -> None:
    base = ScenarioConfig()
    assert task_slots(base)[0] > base.arrival_rate * base.horizon  # with the Poisson margin
    for change in ({"num_agents": 60}, {"arrival_rate": 1.2}, {"horizon": 600}):
        assert env_bytes(8, base.replace(**change)) > env_bytes(8, base)
    assert env_bytes(16, base) > env_bytes(8, base)
    check_evaluation(base, 500, 250, policies=12)  # the default comparison fits
    with pytest.raises(ValueError, match=r"agent-steps.*one week\); lower --episodes"):
        check_evaluation(base.replace(num_agents=1000), 4 * 10**6, 1)  # fits, takes 9 days


def test_decentralised_runs_are_sized_by_the_local_kernels() -> None:
    from stagrl.limits import GIB, local_slots
    from stagrl.presets import preset

    big = preset("scaled-n10000")  # 36.5 km, 200 tasks/s: a fleet at the paper's density
    # every agent sees about what it sees at N = 30, so K does not grow with the fleet
    assert abs(local_slots(big) - local_slots(preset("scaled-n100"))) <= 2
    assert local_slots(big.replace(relay_hops=1)) > local_slots(big)
    assert env_bytes(1, big, dense=False) < GIB < env_bytes(1, big)
    check_evaluation(big, 1, 1, dense=False)  # decentralised: runs in about 0.5 GiB
    with pytest.raises(ValueError, match="memory"):
        check_evaluation(big, 1, 1)  # a centralised allocator holds [E, N, A]
    base = ScenarioConfig()
    assert env_bytes(8, base, dense=False) <= env_bytes(8, base)


def test_outputs_create_parents_and_the_readme_example_works(tmp_path: Path) -> None:
    res = stagrl("evaluate", "--policy", "greedy", *TINY, "--episodes", "2",
                 "--json", "results/greedy.json", cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "results" / "greedy.json").is_file()
    # in a log (stderr not a terminal): one progress line per batch, with ETA and TCR
    assert "greedy: 2/2 episodes" in res.stderr and "ETA" in res.stderr and "TCR" in res.stderr
    target = outputs.prepare_file(tmp_path / "a" / "b" / "c.png", "--out")
    assert target.parent.is_dir() and not list(target.parent.iterdir())  # probe removed
    with pytest.raises(ValueError, match="--out .* is a folder; expected a file path"):
        outputs.prepare_file(tmp_path / "a", "--out")


def test_help_has_no_doubled_percent() -> None:
    res = stagrl("evaluate", "--help")
    assert res.returncode == 0 and "95% CI" in res.stdout and "%%" not in res.stdout
    train = stagrl("train", "--help")
    assert "--allow-empty-replay" in train.stdout and "2.6 GB" in train.stdout


def test_stale_temps_are_removed_on_start_and_live_ones_kept(tmp_path: Path) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()  # fmt: skip
    stale = [tmp_path / f".checkpoint.pt.{dead}.abcd1234.tmp"]  # our name, writer gone
    live = tmp_path / f".checkpoint.pt.{os.getppid()}.abcd1234.tmp"  # its writer is alive
    kept = [  # not provably ours, or not provably abandoned: left alone
        tmp_path / "notes.tmp",
        tmp_path / ".replay.pt.abcd_123.tmp",  # no pid in the name
        tmp_path / ".progress.csv.tmp",  # a fixed name: whose?
        tmp_path / ".notes.tmp",
        tmp_path / f".x.{dead}.ABCD1234.tmp",  # mkstemp never makes capitals
    ]
    for path in (*stale, live, *kept):
        path.write_bytes(b"x" * 10)
    (tmp_path / f".d.{dead}.abcd1234.tmp").mkdir()  # a folder of that name is not a temp
    removed = outputs.remove_stale_temps(tmp_path)
    assert sorted(removed) == sorted(stale)
    assert live.exists() and all(p.exists() for p in kept)
    (tmp_path / f".d.{dead}.abcd1234.tmp").rmdir()
    # the atomic write's own temp carries its pid, and is gone once the write is done
    atomic_write(tmp_path / "x.json", lambda fh: fh.write("{}"))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [live.name, *(p.name for p in kept), "x.json"]
    )
    # a train run removes the stale temps of its folder on start
    run = tmp_path / "run"
    run.mkdir()
    (run / f".checkpoint.pt.{dead}.abcd1234.tmp").write_bytes(b"x")
    res = stagrl("train", "stagrl", *TINY, "--num-envs", "2", "--ppo", "epochs=1",
                 "--eval-every", "0", "--iterations", "1", "--out", str(run))  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]


def test_train_without_budget_says_it_runs_until_interrupted(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "stagrl.cli", "train", "stagrl", *TINY, "--num-envs", "2",
         "--ppo", "epochs=1", "--eval-every", "0", "--out", str(tmp_path / "run")],
        stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    seen = [proc.stderr.readline()]
    # in a log: a line per iteration, then SIGTERM writes the last completed one
    while seen[-1] and not seen[-1].startswith("stagrl: iteration 1,"):
        seen.append(proc.stderr.readline())
    assert any("runs until interrupted" in line for line in seen), seen
    assert seen[-1].startswith("stagrl: iteration 1,"), seen
    proc.send_signal(signal.SIGTERM)
    rest = proc.stderr.read()
    assert proc.wait(timeout=120) == 130
    assert "interrupted by SIGTERM: wrote" in rest and "--resume" in rest
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_kill_9_of_reproduce_leaves_no_worker(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "stagrl.cli", "reproduce", "table2", "--policy", "greedy",
         "--episodes", "400", "--shard-size", "20", "--workers", "2", "--no-progress",
         "--out", str(tmp_path / "rp")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
    )  # fmt: skip
    workers: list[int] = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        workers = [p for p in _children(proc.pid) if _alive(p)]
        cmd = [Path(f"/proc/{p}/cmdline").read_bytes() for p in workers if _alive(p)]
        if sum(b"spawn_main" in c for c in cmd) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the sweep ended before its workers were seen"
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.2)
    assert workers and not [p for p in workers if _alive(p)]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_a_sweep_child_gets_sigterm_when_its_parent_is_killed(tmp_path: Path) -> None:
    marker = tmp_path / "got-sigterm"
    child = (
        "import signal, sys, time\n"
        "from stagrl.experiments.lifecycle import watch_parent_from_env\n"
        f"signal.signal(signal.SIGTERM, lambda *a: (open({str(marker)!r}, 'w').close(), "
        "sys.exit(0)))\n"
        "watch_parent_from_env()\n"
        "time.sleep(120)\n"
    )
    parent = (
        "import subprocess, sys, time\n"
        "from stagrl.experiments.lifecycle import child_env\n"
        f"p = subprocess.Popen([sys.executable, '-c', {child!r}], env=child_env(), "
        "start_new_session=True)\n"  # as sweep starts its seeds: out of the parent's group
        "print(p.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    pid = int(proc.stdout.readline())
    time.sleep(3)  # the child imports stagrl and installs its handler
    proc.kill()  # SIGKILL: nothing runs in the parent
    proc.wait()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and _alive(pid):
        time.sleep(0.2)
    assert not _alive(pid) and marker.exists()  # it ended, through its SIGTERM handler

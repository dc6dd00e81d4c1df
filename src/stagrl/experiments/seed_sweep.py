"""Several training seeds of one run, as local processes or Ray tasks (``stagrl sweep train``).

Seed ``s`` trains into ``OUT/seed-s`` with the given ``stagrl train`` arguments plus
``--seed s --out OUT/seed-s``; a folder that already holds a checkpoint is resumed
(``--resume``), so rerunning the same command after an interruption finishes the sweep.
Every seed is one ``stagrl train`` process: its budget (``--minutes`` / ``--iterations``),
checkpoints, log and error handling are the trainer's own. Local processes run at most
``workers`` at a time, each in its own process group, and are stopped with the parent
(SIGINT / SIGTERM); a parent killed outright (SIGKILL) takes them along too: each child
gets SIGTERM when its parent ends (:func:`stagrl.experiments.lifecycle.child_env`), so it
writes its last iteration and exits. Nothing is created before the arguments are checked
(and, with Ray, the cluster reached). With Ray, each seed is a task that runs the same
process on a worker (the folders must be on a file system the workers share).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from stagrl.experiments.lifecycle import child_env, sigterm_as_interrupt
from stagrl.experiments.run_loop import CHECKPOINT

RESERVED = ("--seed", "--out", "--resume")  # set by the sweep, per seed


def seed_dir(out: str | os.PathLike[str], seed: int) -> Path:
    return Path(out) / f"seed-{seed}"


def seed_command(
    train_args: Sequence[str], seed: int, out: str | os.PathLike[str], threads: int = 1
) -> list[str]:
    """The ``stagrl train`` command line of one seed (``--resume`` when its folder already
    holds a checkpoint)."""
    for arg in train_args:
        if arg.split("=", 1)[0] in RESERVED:
            raise ValueError(f"sweep train sets {arg.split('=', 1)[0]} itself; drop it")
    folder = seed_dir(out, seed)
    cmd = [sys.executable, "-m", "stagrl.cli", "--threads", str(threads), "train"]
    cmd += [*train_args, "--seed", str(seed), "--out", str(folder)]
    if (folder / CHECKPOINT).exists():
        cmd.append("--resume")
    return cmd


def _run_one(cmd: list[str], log: str) -> int:
    """One seed's process, its output appended to ``log`` (a Ray task runs this too)."""
    with open(log, "a") as fh:
        return subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, env=child_env())


def sweep_train(
    train_args: Sequence[str],
    seeds: Sequence[int],
    out: str | os.PathLike[str],
    workers: int = 1,
    ray_address: str | None = None,
    threads: int = 1,
    log: Callable[[str], None] = print,
) -> dict[int, int]:
    """Train every seed of ``seeds`` (see the module docstring). Returns ``{seed: exit
    status}``; each seed's output is in ``OUT/seed-s.log``."""
    seeds = list(dict.fromkeys(int(s) for s in seeds))
    if not seeds:
        raise ValueError("--seeds: give at least one seed")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers must be a positive integer, got {workers!r}")
    root = Path(out)
    cmds = {s: seed_command(train_args, s, root, threads) for s in seeds}
    logs = {s: str(root / f"seed-{s}.log") for s in seeds}
    if ray_address is not None:
        return _sweep_ray(cmds, logs, ray_address, log, root)
    root.mkdir(parents=True, exist_ok=True)
    return _sweep_local(cmds, logs, workers, log)


def _sweep_local(cmds, logs, workers: int, log) -> dict[int, int]:
    pending = list(cmds)
    running: dict[int, tuple[subprocess.Popen, object]] = {}
    status: dict[int, int] = {}

    restore = sigterm_as_interrupt()
    try:
        while pending or running:
            while pending and len(running) < workers:
                seed = pending.pop(0)
                fh = open(logs[seed], "a")
                # its own process group: a terminal's Ctrl-C reaches the sweep, which stops
                # each seed with SIGTERM (the trainer writes its last iteration)
                proc = subprocess.Popen(
                    cmds[seed],
                    stdout=fh,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                    env=child_env(),  # SIGTERM when the sweep ends, however it ends
                )
                running[seed] = (proc, fh)
                log(f"seed {seed}: started (log {logs[seed]})")
            for seed in list(running):
                proc, fh = running[seed]
                if proc.poll() is not None:
                    fh.close()
                    status[seed] = proc.returncode
                    del running[seed]
                    log(f"seed {seed}: exit {proc.returncode}")
            time.sleep(0.5)
    except KeyboardInterrupt:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        for proc, _ in running.values():
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for proc, fh in running.values():
            proc.wait()
            fh.close()
        raise KeyboardInterrupt("sweep interrupted; rerun the same command to resume") from None
    finally:
        restore()
    return status


def _sweep_ray(cmds, logs, address: str, log, root: Path) -> dict[int, int]:
    from stagrl.experiments.distributed import ray_session

    with ray_session(None if address == "local" else address) as ray:
        root.mkdir(parents=True, exist_ok=True)
        task = ray.remote(num_cpus=1)(_run_one)
        refs = {seed: task.remote(cmds[seed], logs[seed]) for seed in cmds}
        status: dict[int, int] = {}
        try:
            for seed, ref in refs.items():
                status[seed] = int(ray.get(ref))
                log(f"seed {seed}: exit {status[seed]}")
        except KeyboardInterrupt:
            for ref in refs.values():
                ray.cancel(ref, force=True)
            raise
    return status

"""Where a sweep's jobs run: in this process, in a local process pool, or as Ray tasks,
behind one interface (:class:`Executor`; :func:`make_executor` picks one).

A :class:`Job` is one call ``fn(*args)`` of a module-level function (process pools and Ray
run it by reference), optionally with a file it reads (``ship``: path and sha256) that a
Ray worker on another machine lacks: the Ray executor puts its bytes in the object store
once per file and passes them as the call's last argument. Each result goes to
``done(job, result)`` as it arrives (completion order, not submission order). An
interrupt stops the running jobs (pool workers terminated, Ray tasks cancelled); what
``done`` has recorded is kept. Pool workers also end when the parent is killed outright
(:func:`stagrl.experiments.lifecycle.die_with_parent`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch

from stagrl.experiments.lifecycle import die_with_parent

Done = Callable[["Job", Any], None]


@dataclass(frozen=True)
class Job:
    """One call ``fn(*args)``; ``tag`` is the caller's (it comes back with the result)."""

    args: tuple[Any, ...]
    tag: Any = None
    ship: tuple[str, str] | None = None  # (path, sha256) of a file a remote worker may lack


class Executor(Protocol):
    def run(self, fn: Callable[..., Any], jobs: Sequence[Job], done: Done) -> None: ...


def _one_line(exc: BaseException) -> str:
    return " ".join((str(exc).strip() or type(exc).__name__).split())


class InlineExecutor:
    """Every job in this process, in the order given."""

    def run(self, fn: Callable[..., Any], jobs: Sequence[Job], done: Done) -> None:
        for job in jobs:
            done(job, fn(*job.args))


def _init_worker(threads: int, parent: int) -> None:
    die_with_parent(parent)  # also when the parent is killed with SIGKILL
    torch.set_num_threads(threads)


class PoolExecutor:
    """``workers`` spawned local processes with ``threads`` torch threads each."""

    def __init__(self, workers: int, threads: int = 1) -> None:
        self.workers, self.threads = workers, threads

    def run(self, fn: Callable[..., Any], jobs: Sequence[Job], done: Done) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = mp.get_context("spawn")  # no fork of a parent holding torch/OpenMP threads
        pool = ProcessPoolExecutor(
            self.workers,
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(self.threads, os.getpid()),
        )
        try:
            futures = {pool.submit(fn, *job.args): job for job in jobs}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
        except BaseException:
            # interrupted: stop the running jobs now (what done() recorded is kept)
            procs = list(getattr(pool, "_processes", {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for proc in procs:
                proc.terminate()
            raise
        pool.shutdown()


def import_ray() -> Any:
    """The ``ray`` module, or a one-line ``ValueError`` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise ValueError(
            "--ray needs Ray, which is not installed: pip install 'stagrl[ray]'"
        ) from exc
    return ray


class RayExecutor:
    """Ray tasks (one CPU each) on the cluster at ``address`` (``"auto"``: a running local
    cluster or a new one); a cluster this executor started is shut down afterwards."""

    def __init__(self, address: str) -> None:
        self.address = address

    def run(self, fn: Callable[..., Any], jobs: Sequence[Job], done: Done) -> None:
        with ray_session(None if self.address == "auto" else self.address) as ray:
            self._run(ray, fn, jobs, done)

    def _run(self, ray: Any, fn: Callable[..., Any], jobs: Sequence[Job], done: Done) -> None:
        pending: dict[Any, Job] = {}
        try:
            # a worker that dies (OOM, lost node) is rerun by Ray up to max_retries times
            remote = ray.remote(max_retries=3, num_cpus=1)(fn)
            blobs: dict[str, Any] = {}
            for job in jobs:
                blob = None
                if job.ship is not None:
                    path, sha = job.ship
                    if sha not in blobs:
                        blobs[sha] = ray.put(Path(path).read_bytes())
                    blob = blobs[sha]
                pending[remote.remote(*job.args, blob)] = job
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    done(pending.pop(ref), ray.get(ref))
        except BaseException:
            for ref in list(pending):
                ray.cancel(ref, force=True)
            raise


@contextlib.contextmanager
def ray_session(address: str | None) -> Iterator[Any]:
    """The ``ray`` module, connected to the cluster at ``address`` (None: a new local one)
    unless it already is. A cluster started here is shut down on exit and its temporary
    folder (sockets, logs, spilled objects) removed; one reached is left as it was.
    ``ValueError`` (one line) when Ray is missing or the cluster cannot be reached."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    temp = None
    kwargs: dict[str, Any] = {"address": address, "log_to_driver": False}
    if address is None and not os.environ.get("RAY_ADDRESS"):
        temp = tempfile.mkdtemp(prefix="stagrl-ray-")  # ours alone: removed on exit
        kwargs["_temp_dir"] = temp
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        if temp is not None:
            shutil.rmtree(temp, ignore_errors=True)
        raise ValueError(f"cannot start or reach Ray at {address or 'a new local cluster'!r}: "
                         f"{_one_line(exc)}") from exc  # fmt: skip
    try:
        yield ray
    finally:
        ray.shutdown()
        if temp is not None:
            shutil.rmtree(temp, ignore_errors=True)


def make_executor(
    workers: int = 1, ray_address: str | None = None, threads: int = 1, jobs: int = 2
) -> Executor:
    """Ray when ``ray_address`` is given, else a pool of ``workers`` processes when there
    are several workers and several ``jobs``, else this process."""
    if ray_address is not None:
        return RayExecutor(ray_address)
    if workers > 1 and jobs > 1:
        return PoolExecutor(workers, threads)
    return InlineExecutor()

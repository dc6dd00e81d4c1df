"""Processes that end cleanly: SIGTERM handled as SIGINT, and workers that end with their
parent.

:func:`sigterm_as_interrupt`: while a long command runs, SIGTERM (what ``timeout``,
Docker and Slurm send) raises ``KeyboardInterrupt`` as Ctrl-C does, so the same code
writes what is finished and stops the workers.

A worker pool's processes outlive a parent killed with SIGKILL (nothing runs in the parent
to stop them), each holding its envs and models. :func:`die_with_parent` is the pool's
initializer part that prevents it, twice over:

- on Linux, ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the worker when the
  process that started it exits (however it exits);
- everywhere, a daemon thread that checks every :data:`POLL_S` seconds whether the parent
  is still alive and ends the worker (``os._exit``) when it is not. This also covers a
  worker started by a helper process (a fork server) rather than by the parent itself.

A child that should stop cleanly rather than at once (a ``stagrl train`` of
``stagrl sweep train``, which writes its last iteration on SIGTERM) asks for SIGTERM
instead: ``die_with_parent(pid, signal.SIGTERM)``; the watchdog then sends it SIGTERM and
ends it outright only if it is still running :data:`GRACE_S` seconds later. Such children
are started with :data:`PARENT_ENV` set to the parent's pid (:func:`child_env`), and
``stagrl`` calls :func:`watch_parent_from_env` first thing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time

POLL_S = 0.5
GRACE_S = 120.0  # a SIGTERM'd child's time to write its checkpoint before os._exit
PARENT_ENV = "STAGRL_PARENT_PID"


def sigterm_as_interrupt():
    """Handle SIGTERM as SIGINT (``KeyboardInterrupt("SIGTERM")``) until the returned
    function is called; a no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, previous)


PR_SET_PDEATHSIG = 1


def _pdeathsig(sig: int = signal.SIGKILL) -> bool:
    """Ask the kernel for ``sig`` when the parent exits; whether it was granted."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False  # the watchdog thread still runs


def parent_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def die_with_parent(parent_pid: int, sig: int = signal.SIGKILL) -> None:
    """End this process when ``parent_pid`` ends (call it first in a worker): at once
    (``sig`` SIGKILL) or by ``sig`` (SIGTERM: a clean stop, then os._exit after GRACE_S)."""
    direct = os.getppid() == parent_pid
    kernel = direct and _pdeathsig(sig)  # the kernel sends sig itself

    def orphaned() -> bool:
        # a direct child is re-parented the moment its parent exits (even while the parent
        # is a zombie nobody has reaped); otherwise ask whether the pid still exists
        return os.getppid() != parent_pid if direct else not parent_alive(parent_pid)

    def end() -> None:
        if sig == signal.SIGKILL:
            os._exit(1)
        if not kernel:  # one signal only: a second would cut the handler's clean stop short
            os.kill(os.getpid(), sig)  # the process's own handler stops it cleanly
        time.sleep(GRACE_S)
        os._exit(1)

    if orphaned():  # the parent died before we got here (before prctl too, it may be)
        kernel = False
        if sig == signal.SIGKILL:
            os._exit(1)

    def watch() -> None:
        while not orphaned():
            time.sleep(POLL_S)
        end()

    threading.Thread(target=watch, name="stagrl-parent-watch", daemon=True).start()


def child_env(sig: int = signal.SIGTERM) -> dict[str, str]:
    """The environment of a ``stagrl`` child process that ends with this one (by ``sig``)."""
    return {**os.environ, PARENT_ENV: f"{os.getpid()}:{int(sig)}"}


def watch_parent_from_env() -> None:
    """In a ``stagrl`` process started with :func:`child_env`: end with that parent. The
    variable is removed, so this process's own children do not inherit it."""
    value = os.environ.pop(PARENT_ENV, "")
    pid, _, sig = value.partition(":")
    if pid.isdigit() and sig.isdigit():
        die_with_parent(int(pid), int(sig))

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


def _pdeathsig() -> None:
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass  # the watchdog thread still runs


def parent_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def die_with_parent(parent_pid: int) -> None:
    """End this process when ``parent_pid`` ends (call it first in a worker)."""
    direct = os.getppid() == parent_pid
    if direct:
        _pdeathsig()

    def orphaned() -> bool:
        # a direct child is re-parented the moment its parent exits (even while the parent
        # is a zombie nobody has reaped); otherwise ask whether the pid still exists
        return os.getppid() != parent_pid if direct else not parent_alive(parent_pid)

    if orphaned():
        os._exit(1)  # the parent died before we got here

    def watch() -> None:
        while True:
            time.sleep(POLL_S)
            if orphaned():
                os._exit(1)

    threading.Thread(target=watch, name="stagrl-parent-watch", daemon=True).start()

"""The ``stagrl`` command.

::

    stagrl evaluate [--policy NAME ...] [--agents N] [--rate L] [--episodes K] [--seed S]
                    [--num-envs E] [--json PATH] [--set key=value ...]
    stagrl render --policy NAME --out episode.gif [--agents N] [--rate L] [--seed S]
                  [--steps K] [--fps F]
    stagrl bench env [--num-envs E ...] [--steps K] [--torchrl]
    stagrl bench train ALGO [--num-envs E] [--iterations K]
    stagrl train ALGO --out DIR [--agents N] [--rate L] [--minutes M | --iterations K]
                 [--recipe NAME | --config FILE] [--ablation NAME] [--num-envs E] [--seed S]
                 [--resume] [--ppo key=value ...]
                 [--maddpg key=value ...]
    stagrl sweep train --seeds S ... --out DIR [--workers W] [--ray ADDRESS] -- TRAIN_ARGS
    stagrl reproduce table2|table3|table4|fig1|fig2|all [--episodes K] [--quick]
                     [--ray ADDRESS|auto] [--out DIR] [--workers W] [--checkpoint PATH]
    stagrl report [--from DIR] [--data PATH] [--page PATH] [--check]
    stagrl benchmarl --out DIR [--algorithm NAME] [--loggers NAME ...] [--preset NAME]
                     [--agents N] [--rate L] [--horizon T] [--frames F] [--num-envs E]
                     [--eval-episodes K] [--seed S] [--experiment KEY=VALUE ...]
                     [--evaluate-checkpoint PT]
    stagrl zoo [--check] [--name NAME ...] [--zoo PATH]

One module per command (``stagrl/cli/<command>.py``) holds its ``add_parser(sub)`` and its
``run(args) -> exit status``; :data:`COMMANDS` lists them in ``--help`` order. Handlers
check flags and call library functions (``stagrl.experiments``). Bad input of any kind
ends with one line ``stagrl: error: <message>`` on stderr and exit status 2.
"""

from __future__ import annotations

import math
import os
import re
import sys
from collections.abc import Sequence
from types import ModuleType

import torch

from stagrl import __version__
from stagrl.cli import (
    bench,
    benchmarl,
    evaluate,
    plot,
    render,
    report,
    reproduce,
    suite,
    sweep,
    train,
    zoo,
)
from stagrl.cli.common import (
    EXIT_USAGE,
    PROG,
    Parser,
    UsageError,
    build_config,
    parse_policy_opts,
    parse_set,
    parse_value,
)

# command name -> its module (add_parser, run), in the order of ``stagrl --help``
COMMANDS: dict[str, ModuleType] = {
    "evaluate": evaluate,
    "suite": suite,
    "render": render,
    "plot": plot,
    "bench": bench,
    "train": train,
    "sweep": sweep,
    "reproduce": reproduce,
    "report": report,
    "benchmarl": benchmarl,
    "zoo": zoo,
}


def build_parser() -> Parser:
    parser = Parser(prog=PROG, description="STA-GRL UAV-swarm task allocation simulator")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        metavar="T",
        help="torch intra-op threads (default 1: the batched ops here are small, and extra "
        "threads spin-wait badly when other jobs share the cores)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS.values():
        module.add_parser(sub)
    return parser


def _one_line(message: str) -> str:
    return re.sub(r"\s*\n\s*", " ", str(message)).strip()


_LOWER = "lower --num-envs, --episodes, --agents, --rate or horizon"
MAX_INT = 2**53  # any integer flag (--seed, --episodes, ...): exact as a float
MAX_THREADS = 256  # torch / OpenBLAS thread creation crashes (SIGSEGV) far above the cores
_FLAGS = {"num_agents": "--agents", "arrival_rate": "--rate", "changes": "--set"}


def max_threads() -> int:
    """The most ``--threads`` allowed: 4 x the usable CPUs, at most MAX_THREADS."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_THREADS, 4 * cpus))


def _check_numbers(args) -> None:
    """Every number a flag gave, checked before any command looks at it: integers within
    +-2**53 (seeds >= 0), floats finite (``ValueError`` naming the flag)."""
    for dest, value in vars(args).items():
        flag = _FLAGS.get(dest, "--" + dest.replace("_", "-"))
        stack = [value]
        while stack:
            item = stack.pop()
            if isinstance(item, list | tuple):
                stack.extend(item)
            elif isinstance(item, bool):
                continue
            elif isinstance(item, int):
                low = 0 if dest in ("seed", "seeds", "eval_seed") else -MAX_INT
                if not low <= item <= MAX_INT:
                    raise ValueError(f"{flag} must be an integer in [{low}, 2**53], got {item}")
            elif isinstance(item, float) and not math.isfinite(item):
                raise ValueError(f"{flag} must be a finite number, got {item}")


def _error(message: str) -> int:
    print(f"{PROG}: error: {_one_line(message)}", file=sys.stderr)
    return EXIT_USAGE


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``stagrl`` command; returns the exit status (2 for bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    from stagrl.experiments.lifecycle import sigterm_as_interrupt, watch_parent_from_env

    watch_parent_from_env()  # a child of `stagrl sweep train` ends with it
    restore = sigterm_as_interrupt()  # SIGTERM ends any command as Ctrl-C does, start to end
    try:
        args = build_parser().parse_args(argv)
        args.argv = argv
        if not 1 <= args.threads <= max_threads():
            raise ValueError(
                f"--threads must be an integer in [1, {max_threads()}] (4 x the usable CPUs, "
                f"at most {MAX_THREADS}), got {args.threads}"
            )
        _check_numbers(args)
        torch.set_num_threads(args.threads)
        return COMMANDS[args.command].run(args)
    except SystemExit as exc:  # --help / --version
        return exc.code if isinstance(exc.code, int) else 0
    except (UsageError, ValueError) as exc:
        return _error(str(exc))
    except MemoryError as exc:  # the estimate (stagrl.limits) let it through: last resort
        return _error(f"out of memory ({_one_line(str(exc)) or 'MemoryError'}); {_LOWER}")
    except RuntimeError as exc:
        if "alloc" not in str(exc).lower():
            raise
        return _error(f"out of memory ({_one_line(str(exc))[:200]}); {_LOWER}")
    except OSError as exc:  # a file we were given or told to write
        where = f"{exc.filename}: " if exc.filename else ""
        return _error(f"{where}{exc.strerror or _one_line(str(exc))}")
    except KeyboardInterrupt as exc:
        sig = exc.args[0] if exc.args and isinstance(exc.args[0], str) else ""
        why = f" by {sig}" if sig.startswith("SIG") else ""
        print(f"{PROG}: interrupted{why}", file=sys.stderr)
        return 130
    finally:
        restore()


__all__ = [
    "COMMANDS",
    "EXIT_USAGE",
    "PROG",
    "UsageError",
    "build_config",
    "build_parser",
    "main",
    "parse_policy_opts",
    "parse_set",
    "parse_value",
]

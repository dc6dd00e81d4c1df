"""What the scripts in this folder share: the `stagrl` command's error contract (bad input
is one ``SCRIPT: error: ...`` line on stderr and exit status 2), ``--set key=value``
scenario overrides, and where the docs live.

A script calls ``sys.exit(run(main))`` under ``if __name__ == "__main__"``; ``main(argv)``
parses with :func:`parser` and raises :class:`UsageError` (or ``ValueError``) for bad input.
Only :func:`scenario` imports stagrl, so a script that does not call it (``step_cost.py``)
also runs against an older source tree (``PYTHONPATH=OTHER/src``).
"""

from __future__ import annotations

import argparse
import inspect
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from stagrl.config import ScenarioConfig

DOCS = Path(__file__).resolve().parents[1] / "docs"
EXIT_USAGE = 2


class UsageError(Exception):
    """Bad command-line input; reported as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    # argparse would print the usage block and exit; we want one line (see run)
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


def parser(script: str, doc: str | None) -> Parser:
    """An argument parser named after ``script`` (``__file__``) whose errors raise
    :class:`UsageError`; its description is the first paragraph of ``doc``."""
    first = (doc or "").strip().split("\n\n")[0]
    return Parser(prog=Path(script).name, description=first)


def add_scenario(p: argparse.ArgumentParser, agents: bool = True) -> None:
    """``--agents N`` and ``--rate L`` (when ``agents``) and ``--set KEY=VALUE``, read by
    :func:`scenario` (ScenarioConfig defaults where not given)."""
    if agents:
        p.add_argument("--agents", dest="num_agents", type=int, metavar="N", help="UAVs N")
        p.add_argument("--rate", dest="arrival_rate", type=float, metavar="L", help="lambda")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a ScenarioConfig field (repeatable)")  # fmt: skip


def scenario(args: argparse.Namespace, **fixed) -> ScenarioConfig:
    """ScenarioConfig defaults, then ``fixed``, then ``--agents`` / ``--rate`` / ``--set``."""
    from stagrl.cli.common import parse_set
    from stagrl.config import ScenarioConfig

    overrides = parse_set(args.set)
    for flag, key in (("--agents", "num_agents"), ("--rate", "arrival_rate")):
        value = getattr(args, key, None)
        if value is None:
            continue
        if key in overrides and overrides[key] != value:
            raise UsageError(f"{flag} {value} conflicts with --set {key}={overrides[key]}")
        overrides[key] = value
    return ScenarioConfig.from_dict({**fixed, **overrides})


def run(main: Callable[[Sequence[str] | None], object], argv: Sequence[str] | None = None) -> int:
    """Call ``main(argv)``; 0 when it returns, 2 with one line on stderr for bad input."""
    prog = Path(inspect.getfile(main)).name
    try:
        main(argv)
    except SystemExit as exc:  # --help, or sys.exit(message)
        if exc.code is None or isinstance(exc.code, int):
            return exc.code or 0
        print(exc.code, file=sys.stderr)
        return 1
    except (UsageError, ValueError) as exc:
        return error(prog, str(exc))
    except OSError as exc:  # a file we were given or told to write
        where = f"{exc.filename}: " if exc.filename else ""
        return error(prog, f"{where}{exc.strerror or exc}")
    return 0


def error(prog: str, message: str) -> int:
    """Print ``PROG: error: MESSAGE`` as one line on stderr; the usage exit status (2)."""
    line = re.sub(r"\s*\n\s*", " ", message).strip()
    print(f"{prog}: error: {line}", file=sys.stderr)
    return EXIT_USAGE


def rewrite_block(path: Path, begin: str, end: str, lines: Sequence[str]) -> Path:
    """Replace ``path``'s text from ``begin`` to ``end`` (both markers included) by
    ``lines`` (which hold the markers), keeping the rest of the page; ``UsageError`` when
    either marker is missing."""
    text = path.read_text()
    if begin not in text or end not in text:
        raise UsageError(f"{path} has no {begin} ... {end} block to rewrite")
    head, _, rest = text.partition(begin)
    _, _, tail = rest.partition(end)
    path.write_text(head + "\n".join(lines) + tail)
    return path


__all__ = [
    "DOCS", "UsageError", "add_scenario", "error", "parser", "rewrite_block", "run", "scenario",
]  # fmt: skip

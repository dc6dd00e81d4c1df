"""What several commands share: the one-line error contract, ``--set key=value`` parsing,
the scenario and learned-policy flags, and output-path checks."""

from __future__ import annotations

import argparse
import inspect
import math
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from stagrl.config import ScenarioConfig
from stagrl.outputs import check_dir, check_file
from stagrl.policies import POLICIES

PROG = "stagrl"
EXIT_USAGE = 2


class UsageError(Exception):
    """Bad command-line input; reported as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    # argparse would print the usage block and exit; we want one line and to return.
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


# ---------------------------------------------------------------------- --set key=value
def parse_value(text: str) -> Any:
    """``None``/``null`` -> None, ``true``/``false`` -> bool, then int, float, else str."""
    low = text.strip().lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> ``{key: parsed value}`` (``ValueError`` on bad items)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        if key in out:
            raise ValueError(f"--set {key} given twice")
        out[key] = parse_value(value.strip())
    return out


def build_config(args: argparse.Namespace) -> ScenarioConfig:
    """ScenarioConfig defaults (or ``--scenario``'s preset or file), then ``--agents`` /
    ``--rate``, then ``--set``."""
    spec = getattr(args, "scenario", None)
    base = {} if spec is None else _scenario_fields(spec)
    overrides = {**base, **parse_set(args.set or [])}
    for flag, key in (("--agents", "num_agents"), ("--rate", "arrival_rate")):
        value = getattr(args, key)
        if value is None:
            continue
        if key in overrides and key not in base and overrides[key] != value:
            raise ValueError(f"{flag} {value} conflicts with --set {key}={overrides[key]}")
        overrides[key] = value
    try:
        return ScenarioConfig.from_dict(overrides)
    except ValueError as exc:  # name the flag that gave the field
        for flag, key in (("--agents", "num_agents"), ("--rate", "arrival_rate")):
            if getattr(args, key) is not None and f" {key} " in str(exc):
                raise ValueError(f"{flag} {getattr(args, key)}: {exc}") from None
        raise


def _scenario_fields(spec: str) -> dict[str, Any]:
    """The fields of ``--scenario``'s preset or TOML file (one-line ``ValueError``)."""
    from stagrl.presets import scenario

    try:
        return scenario(spec).to_dict()
    except (OSError, TypeError, ValueError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ValueError(f"--scenario {spec}: {reason}") from None


def add_scenario_file_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|FILE",
        help="start from a scenario preset (e.g. scaled-n1000; `stagrl.presets.preset_names()`) "
        "or a TOML file of ScenarioConfig fields; --agents, --rate and --set apply on top",
    )


def fields_help(title: str, config_cls: type, width: int = 18) -> list[str]:
    """One help line per field of a ``ConfigBase`` dataclass: name, doc, [default]."""
    lines = [title]
    for f in fields(config_cls):
        lines.append(f"  {f.name:<{width}} {f.metadata.get('doc', '')} [{f.default!r}]")
    return lines


def fields_epilog() -> str:
    return "\n".join(
        fields_help(
            "ScenarioConfig fields for --set key=value (default in brackets):", ScenarioConfig
        )
    )


# ---------------------------------------------------------------------- shared flags
def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--agents",
        dest="num_agents",
        type=int,
        default=None,
        metavar="N",
        help="number of UAVs N (default 30)",
    )
    p.add_argument(
        "--rate",
        dest="arrival_rate",
        type=float,
        default=None,
        metavar="L",
        help="mean task arrival rate lambda, tasks/s (default 0.6)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any ScenarioConfig field (repeatable; list below)",
    )


def add_learned_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="PATH",
        help="checkpoint for the learned policy (default: its shipped one in checkpoints/)",
    )
    p.add_argument(
        "--sample",
        action="store_true",
        help="learned policy samples its actions (seeded per episode) instead of argmax",
    )


def check_policies(names: Sequence[str]) -> None:
    """``ValueError`` naming the first unregistered allocator among ``names``."""
    unknown = [n for n in names if n not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policy {unknown[0]!r}; known: {', '.join(POLICIES)}")


def parse_policy_opts(items: Sequence[str], names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``["name.key=value", ...]`` -> ``{name: {key: value}}``, each key checked against
    the allocator's constructor (``ValueError``, one line, otherwise)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        target, sep, value = item.partition("=")
        name, dot, key = target.strip().rpartition(".")
        if not sep or not dot or not name or not key:
            raise ValueError(f"--policy-opt expects NAME.KEY=VALUE, got {item!r}")
        if name not in names:
            raise ValueError(f"--policy-opt {item!r}: policy {name!r} is not being evaluated")
        params = inspect.signature(POLICIES[name].__init__).parameters
        allowed = [k for k in params if k not in ("self", "config")]
        if key not in allowed:
            raise ValueError(
                f"--policy-opt {item!r}: {name} has no option {key!r}; "
                f"options: {', '.join(allowed) or 'none'}"
            )
        if key in out.setdefault(name, {}):
            raise ValueError(f"--policy-opt {name}.{key} given twice")
        out[name][key] = parse_value(value.strip())
    return out


def learned_kwargs(args: argparse.Namespace, names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Constructor options for the learned policies among ``names``."""
    learned = [n for n in names if POLICIES[n].learned]
    if (args.checkpoint is not None or args.sample) and not learned:
        raise ValueError("--checkpoint/--sample apply to a learned policy; none was selected")
    opts: dict[str, Any] = {"deterministic": not args.sample}
    if args.checkpoint is not None:
        opts["checkpoint"] = str(args.checkpoint)
    return {n: dict(opts) for n in learned}


def check_out_path(path: Path, flag: str) -> None:
    """Fail before a long run, not after it, when the output cannot be written there (the
    rules of :mod:`stagrl.outputs`); nothing is created: missing parent folders are made
    when the file is written."""
    check_file(path, flag)


def out_file(text: str) -> Path:
    """argparse ``type`` of a file output (``--json``, a figure's ``--out``): refuses an
    empty path and one ending in ``/`` while the text still shows it (``Path`` drops it)."""
    if not text:
        raise argparse.ArgumentTypeError("is empty; expected a file path")
    if text.endswith("/"):
        raise argparse.ArgumentTypeError(f"{text} ends with '/' (a folder); expected a file path")
    return Path(text)


def out_dir(text: str) -> Path:
    """argparse ``type`` of a folder output (``--out DIR``): refuses an empty path (``Path``
    would make it the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("is empty; expected a folder")
    return Path(text)


def check_out_dir(path: Path, flag: str = "--out") -> None:
    """``--out`` names a folder: it, or its nearest existing parent, must be a writable
    folder (created when the run starts)."""
    check_dir(path, flag)


def check_positive(args: argparse.Namespace, *flags: str, zero: bool = False) -> None:
    """``ValueError`` naming the first ``--flag`` whose value is not > 0 (>= 0: ``zero``)."""
    for flag in flags:
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is None:
            continue
        bad = value < 0 if zero else value <= 0
        if bad or (isinstance(value, float) and not math.isfinite(value)):
            raise ValueError(f"{flag} must be {'>= 0' if zero else '> 0'}, got {value}")


def progress_mode(args: argparse.Namespace) -> bool | str:
    """A bar on a terminal; one line per iteration in a log (nohup ... > log)."""
    return False if args.no_progress else (sys.stderr.isatty() or "lines")

"""The model zoo: ``checkpoints/zoo.toml`` lists every shipped checkpoint.

One ``[[model]]`` table per checkpoint (the file's header comment documents the fields):
its name, file (relative to the zoo's folder), the allocator that loads it, the training
recipe and config file, seed, budget, sha256, training command and the metrics logged
for it. :func:`load_zoo` reads and validates it (unknown keys are errors);
:func:`check_zoo` verifies the files against their sha256 and finds checkpoints the zoo
does not list.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_ZOO = Path("checkpoints") / "zoo.toml"

_REQUIRED = {
    "name": str,
    "file": str,
    "policy": str,
    "algo": str,
    "seed": int,
    "iterations": int,
    "env_steps": int,
    "sha256": str,
    "command": str,
    "used_by": str,
}
_OPTIONAL = {
    "recipe": str,
    "config": str,
    "wall_s": float,
    "equivalent": str,
    "source": str,
    "metrics": dict,
}


@dataclass(frozen=True)
class ZooEntry:
    """One shipped checkpoint (``path`` is ``file`` resolved against the zoo's folder)."""

    name: str
    file: str
    path: Path
    policy: str
    algo: str
    seed: int
    iterations: int
    env_steps: int
    sha256: str
    command: str
    used_by: str
    recipe: str | None = None
    config: str | None = None
    wall_s: float | None = None
    equivalent: str | None = None
    source: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)


def _entry(raw: dict[str, Any], where: str, folder: Path) -> ZooEntry:
    unknown = sorted(set(raw) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        known = ", ".join([*_REQUIRED, *_OPTIONAL])
        raise ValueError(f"{where}: unknown key {unknown[0]!r}; known: {known}")
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise ValueError(f"{where}: missing key {missing[0]!r}")
    for key, kind in {**_REQUIRED, **_OPTIONAL}.items():
        value = raw.get(key)
        ok = value is None or isinstance(value, kind) or (kind is float and type(value) is int)
        if not ok or (kind is int and isinstance(value, bool)):
            raise ValueError(f"{where}: {key} must be {kind.__name__}, got {type(value).__name__}")
    sha = raw["sha256"]
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise ValueError(f"{where}: sha256 must be 64 lowercase hex digits, got {sha!r}")
    if Path(raw["file"]).name != raw["file"]:
        raise ValueError(f"{where}: file must be a name in the zoo's folder, got {raw['file']!r}")
    return ZooEntry(path=folder / raw["file"], **raw)


def load_zoo(path: Path | str = DEFAULT_ZOO) -> list[ZooEntry]:
    """The zoo's entries in file order (``ValueError`` on a malformed zoo, ``OSError`` if
    it cannot be read)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    extra = sorted(set(data) - {"model"})
    if extra:
        raise ValueError(f"{path}: unknown top-level key {extra[0]!r}; known: model")
    models = data.get("model")
    if not isinstance(models, list) or not models:
        raise ValueError(f"{path}: no [[model]] entries")
    entries = [_entry(m, f"{path} model {i + 1}", path.parent) for i, m in enumerate(models)]
    names: set[str] = set()
    files: dict[str, str] = {}  # one file may back several allocators (stagrl-match's scorer)
    for e in entries:
        if e.name in names:
            raise ValueError(f"{path}: name {e.name!r} appears twice")
        names.add(e.name)
        if files.setdefault(e.file, e.sha256) != e.sha256:
            raise ValueError(f"{path}: file {e.file!r} appears twice with different sha256")
    return entries


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_zoo(entries: list[ZooEntry], folder: Path) -> list[str]:
    """One line per problem: an entry whose file is missing or has another sha256, and a
    ``.pt`` file in ``folder`` that no entry lists (empty: the zoo and the folder agree)."""
    problems = []
    for e in entries:
        if not e.path.is_file():
            problems.append(f"{e.name}: {e.path} is missing")
        elif (got := sha256_of(e.path)) != e.sha256:
            problems.append(f"{e.name}: {e.path} has sha256 {got[:16]}…, zoo says {e.sha256[:16]}…")
    listed = {e.path.name for e in entries}
    for pt in sorted(folder.glob("*.pt")):
        if pt.name not in listed:
            problems.append(f"{pt}: not in the zoo")
    return problems


__all__ = ["DEFAULT_ZOO", "ZooEntry", "check_zoo", "load_zoo", "sha256_of"]

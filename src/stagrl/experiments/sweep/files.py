"""How the sweep's records name files: a checkpoint by its sha256, a path relative to the
repository root when it is inside it, and an exception as one line."""

from __future__ import annotations

import hashlib
from pathlib import Path

from stagrl.policies.learned import repo_root


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def display(path: str | Path | None) -> str | None:
    """A path relative to the repository root when it is inside it."""
    if path is None:
        return None
    p = Path(path).resolve()
    try:
        return str(p.relative_to(repo_root().resolve()))
    except ValueError:
        return str(p)


def one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split())

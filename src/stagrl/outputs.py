"""The one rule for output paths, and the clean-up of interrupted atomic writes.

**Output paths** (every ``--out``, ``--json`` and the run and results folders): missing
parent folders are created, then the folder is checked writable by creating and removing
a probe file in it, all before any work starts. A path that cannot be written (a file
where a folder should be, ``/proc``, no permission, read-only) is one ``stagrl: error``
line naming the flag, before any episode runs.

**Temporary files**: :func:`stagrl.utils.atomic_write` writes ``.<name>.<pid>.<random>.tmp``
beside its target and renames it into place; a process killed mid-write leaves that file.
:func:`remove_stale_temps` removes such files whose writer is no longer alive, and every
command that writes into a folder calls it on start.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

# .<target name>.<writer pid>.<mkstemp's random part>.tmp (and older .<name>.<random>.tmp)
_TEMP = re.compile(r"^\.(?P<name>.+?)(?:\.(?P<pid>\d+))?\.[A-Za-z0-9_]{8}\.tmp$")
_FIXED_TEMP = re.compile(r"^\.(?P<name>.+)\.tmp$")  # fixed-name temps (progress.csv's)


def _writable(folder: Path, flag: str, path: Path) -> None:
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".stagrl-probe.", suffix=".tmp")
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot write in {folder}: {_reason(exc)}") from None
    os.close(fd)
    Path(probe).unlink(missing_ok=True)


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _make_folder(folder: Path, flag: str, path: Path) -> None:
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{flag} {path}: {folder} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot create folder {folder}: {_reason(exc)}") from None


def _nearest_folder(start: Path, flag: str, path: Path) -> Path | None:
    """The nearest existing one of ``start`` and its parents (None if none exists);
    ``ValueError`` naming ``flag`` when it is a file: mkdir would say "File exists" or "Not
    a directory"."""
    for ancestor in (start, *start.parents):
        if ancestor.exists():
            if not ancestor.is_dir():
                raise ValueError(f"{flag} {path}: {ancestor} is a file, not a folder")
            return ancestor
    return None


def prepare_file(path: str | os.PathLike[str], flag: str) -> Path:
    """Make ``path`` ready to be written: parents created, folder writable, not a folder
    itself (``ValueError`` naming ``flag`` otherwise). Stale temps of it are removed."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a folder; expected a file path")
    folder = path.parent if str(path.parent) else Path(".")
    _nearest_folder(folder, flag, path)
    _make_folder(folder, flag, path)
    _writable(folder, flag, path)
    remove_stale_temps(folder, path.name)
    return path


def prepare_dir(path: str | os.PathLike[str], flag: str) -> Path:
    """Make the folder ``path`` ready: created with its parents, writable (``ValueError``
    naming ``flag`` otherwise). Stale temps in it are removed."""
    path = Path(path)
    _nearest_folder(path, flag, path)
    _make_folder(path, flag, path)
    _writable(path, flag, path)
    remove_stale_temps(path)
    return path


def check_dir(path: str | os.PathLike[str], flag: str) -> Path:
    """Like :func:`prepare_dir` without creating anything: ``ValueError`` unless ``path``
    could be created and written (the nearest existing ancestor is a writable folder)."""
    path = Path(path)
    folder = _nearest_folder(path, flag, path)
    if folder is not None:
        _writable(folder, flag, path)
    return path


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    except OSError:
        return False
    return True


def remove_stale_temps(folder: str | os.PathLike[str], name: str | None = None) -> list[Path]:
    """Remove the temporary files of interrupted atomic writes in ``folder`` (only those of
    the target ``name`` when given) whose writing process is gone; returns what went.
    A temp of a live process (another command writing there now) is kept."""
    folder = Path(folder)
    removed: list[Path] = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = _TEMP.match(entry.name)
        pid = match["pid"] if match else None
        target = match["name"] if match else None
        if match is None:
            fixed = _FIXED_TEMP.match(entry.name)
            if fixed is None:
                continue
            target = fixed["name"]
        if name is not None and target != name:
            continue
        if pid is not None and _alive(int(pid)):
            continue
        try:
            if entry.is_file() and not entry.is_symlink():
                entry.unlink()
                removed.append(entry)
        except OSError:
            pass
    return removed

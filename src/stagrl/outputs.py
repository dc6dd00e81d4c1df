"""The rules for output paths, the run folder's lock, and the clean-up of interrupted
atomic writes (``docs/errors.md`` says what each rule protects).

**Output paths** (every ``--out``, ``--json`` and the run and results folders) are checked
before any work starts, and nothing is created until the checks pass (:func:`check_file`,
:func:`check_dir`): an empty path, a file path ending in ``/``, a folder where a file
should be (or a file where a folder should be), an existing target that is not a regular
file (a device such as ``/dev/full``, a pipe, a socket), a symlink whose target is missing
or not a regular file, and a folder that cannot be written (``/proc``, no permission,
read-only) are one ``stagrl: error`` line naming the flag. A symlink to a regular file is
written through: the file it points to is replaced atomically, the link is kept
(:func:`stagrl.utils.atomic_write`). Missing parent folders are created when the output is
written.

**Run folders** are locked while a run writes them (:func:`lock_dir`: an advisory
``fcntl.flock`` on ``DIR/.stagrl.lock``, which holds the writer's pid): a second writer is
refused with one line naming the holder's pid, instead of both overwriting each other. The
kernel drops the lock when its process ends, however it ends. An output file that a long
command writes at its end (``evaluate --json``) is locked the same way for the command's
whole run (:func:`lock_file`, ``.<name>.lock`` beside it, removed when the file is written),
so two commands writing one file are refused instead of the last silently winning.

**Temporary files**: :func:`stagrl.utils.atomic_write` writes ``.<name>.<pid>.<random>.tmp``
beside its target and renames it into place; a process killed mid-write leaves that file.
:func:`remove_stale_temps` removes such files only when their name has exactly that form
(the pid and mkstemp's 8-character random part), they are regular files owned by this
user, and the pid in the name is no longer a live process; every command that writes into
a folder calls it on start. Anything else is left alone, whatever its name.
"""

from __future__ import annotations

import os
import re
import stat
import tempfile
from pathlib import Path

# .<target name>.<writer pid>.<mkstemp's random part>.tmp: what atomic_write makes
_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>[1-9]\d{0,9})\.[a-z0-9_]{8}\.tmp$")
LOCK = ".stagrl.lock"  # a run folder's lock file (lock_dir)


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
    path = check_file(path, flag)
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
    if not os.fspath(path):
        raise ValueError(f"{flag} is empty; expected a folder")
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
    the target ``name`` when given): the regular files of this user named as
    :func:`stagrl.utils.atomic_write` names them whose writing process is gone; returns
    what went. A temp of a live process (another command writing there now) is kept, and
    so is every file of another name or owner."""
    folder = Path(folder)
    removed: list[Path] = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = _TEMP.match(entry.name)
        if match is None or (name is not None and match["name"] != name):
            continue
        if _alive(int(match["pid"])):
            continue
        try:
            st = entry.lstat()
            if stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid():
                entry.unlink()
                removed.append(entry)
        except OSError:
            pass
    return removed


# ---------------------------------------------------------------------- output paths
def check_file(path: str | os.PathLike[str], flag: str) -> Path:
    """``ValueError`` naming ``flag`` unless ``path`` can be written as a file (the rules
    of the module docstring); creates nothing. Stale temps of it are removed."""
    text = os.fspath(path)
    if not text:
        raise ValueError(f"{flag} is empty; expected a file path")
    if text.endswith(("/", os.sep)):
        raise ValueError(f"{flag} {text} ends with '/' (a folder); expected a file path")
    path = Path(text)
    _check_target(path, flag)
    folder = path.parent
    nearest = _nearest_folder(folder, flag, path)
    _writable(nearest if nearest is not None else Path("."), flag, path)
    if folder.is_dir():
        remove_stale_temps(folder, path.name)
    return path


def _check_target(path: Path, flag: str) -> None:
    """The existing target of a file output must be a regular file (through a symlink)."""
    if path.is_symlink():
        target = Path(os.path.realpath(path))
        if not target.exists():
            raise ValueError(f"{flag} {path} is a symlink to {target}, which does not exist")
        if not target.is_file():
            raise ValueError(f"{flag} {path} is a symlink to {target}, not to a regular file")
        return
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a folder; expected a file path")
    if path.exists() and not path.is_file():
        raise ValueError(
            f"{flag} {path} exists and is not a regular file (a device, pipe or socket); "
            "refusing to replace it"
        )


class DirLock:
    """An advisory lock held on a run folder (:func:`lock_dir`); :meth:`release` drops it."""

    def __init__(self, fd: int, path: Path) -> None:
        self.fd, self.path = fd, path

    def release(self, remove: bool = False) -> None:
        """Drop the lock (``remove``: delete the lock file first, for a folder that goes)."""
        if self.fd < 0:
            return
        if remove:
            self.path.unlink(missing_ok=True)
        os.close(self.fd)  # closing the descriptor drops the flock
        self.fd = -1


def lock_dir(folder: str | os.PathLike[str], flag: str = "--out") -> DirLock:
    """Lock ``folder`` (which exists) for this process: ``ValueError`` naming the holder's
    pid when another process holds it. The lock is released by :meth:`DirLock.release` or
    when this process ends."""
    return _lock(Path(folder) / LOCK, f"{flag} {folder}", "use another folder")


def lock_file(target: str | os.PathLike[str], flag: str = "--json") -> DirLock:
    """Lock the output file ``target`` for this process (``.<name>.lock`` beside it; its
    folder is created): a second writer of the same file is refused with one line, as
    :func:`lock_dir` refuses a second writer of a run folder. Release it with
    ``release(remove=True)`` once the file is written."""
    path = Path(target)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{flag} {target}: cannot create its folder: {_reason(exc)}") from None
    return _lock(path.parent / f".{path.name}.lock", f"{flag} {target}", "use another file")


def _lock(path: Path, what: str, instead: str) -> DirLock:
    import fcntl

    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as exc:
        raise ValueError(f"{what}: cannot create its lock {path}: {_reason(exc)}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
        os.close(fd)
        raise ValueError(
            f"{what} is in use by another run (pid {holder}); wait for it to end or {instead}"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
    return DirLock(fd, path)

"""Small helpers shared by every layer: validated config dataclasses, shape checks and
atomic file writes."""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, TypeVar

import torch

C = TypeVar("C", bound="ConfigBase")


def doc_field(text: str, **kw: Any) -> Any:
    """A dataclass field whose ``doc`` metadata doubles as CLI help."""
    return dataclasses.field(metadata={"doc": text}, **kw)


def is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def is_num(x: Any) -> bool:
    """A finite real number (bools excluded)."""
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


class ConfigBase:
    """Mixin for frozen config dataclasses: ``need`` for ``__post_init__`` checks,
    ``from_dict`` that rejects unknown keys, ``to_dict`` and ``replace``."""

    def need(self, cond: bool, msg: str) -> None:
        """Raise ``ValueError("invalid <Class>: msg")`` unless ``cond``."""
        if not cond:
            raise ValueError(f"invalid {type(self).__name__}: {msg}")

    def need_positive_ints(self, *names: str) -> None:
        for name in names:
            value = getattr(self, name)
            self.need(
                is_int(value) and value > 0, f"{name} must be a positive integer, got {value!r}"
            )

    def need_bools(self, *names: str) -> None:
        for name in names:
            value = getattr(self, name)
            self.need(isinstance(value, bool), f"{name} must be a bool, got {value!r}")

    def need_imitation(self) -> None:
        """The imitation fields ``bc_teacher`` (a name, '' = none), ``bc_iterations``
        (an integer >= 0) and ``bc_relayed``: the first two both set or neither."""
        teacher, iters = self.bc_teacher, self.bc_iterations  # type: ignore[attr-defined]
        self.need(isinstance(teacher, str), f"bc_teacher must be a name, got {teacher!r}")
        self.need(
            is_int(iters) and iters >= 0, f"bc_iterations must be an integer >= 0, got {iters!r}"
        )
        self.need(
            (iters > 0) == bool(teacher),
            "bc_teacher and bc_iterations > 0 go together (both or neither)",
        )
        self.need_bools("bc_relayed")

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any]) -> C:
        """Build from a mapping; unknown keys are a ``ValueError`` (not silently ignored)."""
        known = cls.field_names()
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"invalid {cls.__name__}: unknown field(s) {unknown}; known: {known}")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    def replace(self: C, **changes: Any) -> C:
        return self.from_dict({**self.to_dict(), **changes})


def check_shape(name: str, tensor: torch.Tensor, expected: tuple[int, ...]) -> None:
    """``ValueError`` with expected and actual shapes unless they match."""
    if tuple(tensor.shape) != expected:
        raise ValueError(f"{name}: expected shape {list(expected)}, got {list(tensor.shape)}")


def check_agent_obs(obs: dict[str, torch.Tensor], features: int) -> tuple[int, int]:
    """``(B, N)`` of ``obs["agent"]``; ``ValueError`` unless it is ``[B, N, features]``."""
    agent = obs["agent"]
    if agent.dim() != 3 or agent.shape[-1] != features:
        raise ValueError(
            f"obs['agent']: expected shape [B, N, {features}], got {list(agent.shape)}"
        )
    return agent.shape[0], agent.shape[1]


def check_global_obs(
    obs: dict[str, torch.Tensor], agent_features: int, task_features: int
) -> tuple[int, int, int]:
    """``(B, N, A)`` of the critics' global view (agents, the A open tasks, targets,
    in-service flags); ``ValueError`` naming the first key of the wrong shape."""
    b, n = check_agent_obs(obs, agent_features)
    tasks = obs["global_tasks"]
    a = tasks.shape[1] if tasks.dim() == 3 else -1
    check_shape("obs['global_tasks']", tasks, (b, a, task_features))
    check_shape("obs['global_task_mask']", obs["global_task_mask"], (b, a))
    check_shape("obs['global_target']", obs["global_target"], (b, n))
    check_shape("obs['in_service']", obs["in_service"], (b, n))
    return b, n, a


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[IO[Any]], None], binary: bool = False
) -> Path:
    """Write ``path`` through ``write(fh)`` on a temporary file in the same folder, then
    rename it into place: a failure never leaves a half-written file, and the old one
    stays until replaced. Missing parent folders are created; a symlink is written
    through (the file it points to is replaced, the link is kept)."""
    path = Path(path)
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    # the writer's pid in the name: a later start removes it only once this process is gone
    # (stagrl.outputs.remove_stale_temps)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp"
    )
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual file mode
        with os.fdopen(
            fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})
        ) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path

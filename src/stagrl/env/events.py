"""The event log of ``SwarmEnv(record_events=True)``, for tests and figures (slow): one
row per service start, completion and expiry, and each step's targets."""

from __future__ import annotations

import torch

from stagrl.env.tasks import TaskTable


def step_events(
    tasks: TaskTable,
    starts: torch.Tensor,
    done: torch.Tensor,
    expired: torch.Tensor,
    t: float,
    t_new: float,
    decided: torch.Tensor,
    travelling: torch.Tensor,
) -> list[dict]:
    """The events of the step from ``t`` to ``t_new`` (s): ``starts`` / ``done [E, N]``
    (service started / completed, per agent), ``expired [E, M]`` (per task), the targets
    ``decided [E, N]`` that drove the step and which agents were ``travelling [E, N]``."""
    rows = []
    for kind, mask in (("start", starts), ("complete", done)):  # [E, N] per agent
        for ei, ai in mask.nonzero().tolist():
            rows.append((kind, ei, int(decided[ei, ai]), ai))
    rows += [("expire", ei, j, -1) for ei, j in expired.nonzero().tolist()]
    events = [
        {
            "t": t_new,
            "env": ei,
            "kind": kind,
            "task": j,
            "agent": ai,
            "arrival": float(tasks.arrival[ei, j]),
            "deadline": float(tasks.deadline[ei, j]),
            "service": float(tasks.service[ei, j]),
        }
        for kind, ei, j, ai in rows
    ]
    events.append(
        {"t": t, "kind": "targets", "target": decided.clone(), "travelling": travelling.clone()}
    )
    return events

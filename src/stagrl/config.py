"""Typed, validated scenario configuration.

Every field of :class:`ScenarioConfig` is a scenario parameter of the paper's UAV swarm
(sections 2 and 4.1) or of our calibration of what the paper leaves unstated; the
defaults and the reasons for them are written up in ``docs/scenario.md``. Field
docstrings double as CLI help (``stagrl evaluate --help``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any

RATE_PROFILES = ("ramp", "constant")


def _doc(text: str, **kw: Any) -> Any:
    return field(metadata={"doc": text}, **kw)


@dataclass(frozen=True)
class ScenarioConfig:
    """The swarm scenario. Units: metres, seconds, tasks per second."""

    num_agents: int = _doc("number of UAVs N", default=30)
    arrival_rate: float = _doc("mean task arrival rate lambda (tasks/s)", default=0.6)
    rate_profile: str = _doc(
        "'ramp': lambda(t) = lambda*(0.5 + t/T) (mean lambda, increasing); 'constant'",
        default="ramp",
    )
    world_size: float = _doc("side of the square world [0, L]^2 (m)", default=2000.0)
    dt: float = _doc("control step (s)", default=1.0)
    horizon: int = _doc("steps per episode T", default=300)
    v_max: float = _doc("speed limit on |v| (m/s)", default=25.0)
    a_max: float = _doc("acceleration limit on |u| (m/s^2)", default=5.0)
    arrival_radius: float = _doc("an agent this close to its goal is placed on it (m)", default=5.0)
    obs_radius: float = _doc("sensing radius R_obs (m)", default=400.0)
    deadline_min: float = _doc("deadline after arrival, lower bound (s)", default=40.0)
    deadline_max: float = _doc("deadline after arrival, upper bound (s)", default=120.0)
    service_min: float = _doc("service duration tau_req, lower bound (s)", default=40.0)
    service_max: float = _doc("service duration tau_req, upper bound (s)", default=80.0)
    energy_capacity: float = _doc("energy at start (arbitrary units)", default=1.0)
    energy_per_metre: float = _doc("energy spent per metre flown", default=1e-4)
    ground_when_empty: bool = _doc(
        "an agent with no energy left stops and takes no tasks", default=False
    )
    w_comp: float = _doc("completion reward weight omega_comp (eq. 7)", default=1.0)
    w_dist: float = _doc("distance penalty weight omega_dist, per metre (eq. 7)", default=0.001)
    w_exp: float = _doc("expiration penalty weight omega_exp (eq. 7)", default=0.5)
    max_obs_tasks: int | None = _doc(
        "cap on observed tasks per agent (nearest kept, drops counted); None = no cap",
        default=None,
    )

    def __post_init__(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"invalid ScenarioConfig: {msg}")

        def is_int(x: Any) -> bool:
            return isinstance(x, int) and not isinstance(x, bool)

        def is_num(x: Any) -> bool:
            return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)

        need(
            is_int(self.num_agents) and self.num_agents > 0,
            f"num_agents must be a positive integer, got {self.num_agents!r}",
        )
        need(
            is_int(self.horizon) and self.horizon > 0,
            f"horizon must be a positive integer, got {self.horizon!r}",
        )
        for name in (
            "arrival_rate",
            "world_size",
            "dt",
            "v_max",
            "a_max",
            "arrival_radius",
            "obs_radius",
            "deadline_min",
            "deadline_max",
            "service_min",
            "service_max",
            "energy_capacity",
            "energy_per_metre",
            "w_comp",
            "w_dist",
            "w_exp",
        ):
            need(
                is_num(getattr(self, name)),
                f"{name} must be a finite number, got {getattr(self, name)!r}",
            )
        need(self.arrival_rate >= 0, f"arrival_rate must be >= 0, got {self.arrival_rate}")
        need(
            self.rate_profile in RATE_PROFILES,
            f"rate_profile must be one of {RATE_PROFILES}, got {self.rate_profile!r}",
        )
        for name in ("world_size", "dt", "v_max", "a_max", "obs_radius", "energy_capacity"):
            need(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        need(self.arrival_radius >= 0, f"arrival_radius must be >= 0, got {self.arrival_radius}")
        need(
            self.energy_per_metre >= 0,
            f"energy_per_metre must be >= 0, got {self.energy_per_metre}",
        )
        need(
            0 < self.deadline_min <= self.deadline_max,
            f"deadline range [{self.deadline_min}, {self.deadline_max}] is empty or not > 0",
        )
        need(
            0 < self.service_min <= self.service_max,
            f"service range [{self.service_min}, {self.service_max}] is empty or not > 0",
        )
        need(
            isinstance(self.ground_when_empty, bool),
            f"ground_when_empty must be a bool, got {self.ground_when_empty!r}",
        )
        need(
            self.max_obs_tasks is None or (is_int(self.max_obs_tasks) and self.max_obs_tasks > 0),
            f"max_obs_tasks must be None or a positive integer, got {self.max_obs_tasks!r}",
        )

    # -- construction helpers -------------------------------------------------------
    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScenarioConfig:
        """Build from a mapping; unknown keys are a ``ValueError`` (not silently ignored)."""
        unknown = sorted(set(data) - set(cls.field_names()))
        if unknown:
            raise ValueError(
                f"invalid ScenarioConfig: unknown field(s) {unknown}; known: {cls.field_names()}"
            )
        return cls(**data)

    def replace(self, **changes: Any) -> ScenarioConfig:
        return self.from_dict({**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # -- derived quantities -------------------------------------------------------------
    def rate_at(self, t: float) -> float:
        """Instantaneous arrival rate lambda(t) (tasks/s)."""
        if self.rate_profile == "constant":
            return self.arrival_rate
        return self.arrival_rate * (0.5 + t / (self.horizon * self.dt))

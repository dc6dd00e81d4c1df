"""Typed, validated scenario configuration.

Every field of :class:`ScenarioConfig` is a scenario parameter of the paper's UAV swarm
(sections 2 and 4.1) or of our calibration of what the paper leaves unstated; the
defaults and the reasons for them are written up in ``docs/scenario.md``. Field
docstrings double as CLI help (``stagrl evaluate --help``).
"""

from __future__ import annotations

from dataclasses import dataclass

from stagrl.utils import ConfigBase, doc_field, is_int, is_num

RATE_PROFILES = ("ramp", "constant")
REWARDS = ("paper", "tcr", "team", "team-done", "coop", "coop-done")  # stagrl.env.reward
PAID_AT_COMPLETION = ("team-done", "coop-done")  # the presets that pay the completion
SHARED_FLIGHT = ("coop", "coop-done")  # the presets that share the distance term
MAX_MAGNITUDE = 1e9  # any float field: far below float32's overflow once squared
MIN_POSITIVE = 1e-6  # a field that must be > 0: far above float32's underflow
MAX_INT = 2**53  # any integer field: exact as a float (the estimates of stagrl.limits)
# the scenario features beyond the paper (docs/scenario.md), each off by default; an
# allocator declares those it handles (Policy.supports) and refuses the others
FEATURES = ("speed_classes", "task_types", "radio_loss", "radio_latency")
MIN_DT = 1e-3  # s: u = (v_des - v) / dt and a_max * dt**2 stay finite in float32


@dataclass(frozen=True)
class ScenarioConfig(ConfigBase):
    """The swarm scenario. Units: metres, seconds, tasks per second."""

    num_agents: int = doc_field("number of UAVs N", default=30)
    arrival_rate: float = doc_field("mean task arrival rate lambda (tasks/s)", default=0.6)
    rate_profile: str = doc_field(
        "'ramp': lambda(t) = lambda*(0.5 + t/T) (mean lambda, increasing); 'constant'",
        default="ramp",
    )
    world_size: float = doc_field("side of the square world [0, L]^2 (m)", default=2000.0)
    dt: float = doc_field("control step (s)", default=1.0)
    horizon: int = doc_field("steps per episode T", default=300)
    v_max: float = doc_field("speed limit on |v| (m/s)", default=25.0)
    a_max: float = doc_field("acceleration limit on |u| (m/s^2)", default=5.0)
    arrival_radius: float = doc_field(
        "an agent this close to its goal is placed on it (m)", default=5.0
    )
    obs_radius: float = doc_field("sensing radius R_obs (m)", default=400.0)
    comm_radius: float = doc_field(
        "an agent hears the current targets of agents within this range (m); "
        "obs['claims'], ours (docs/scenario.md)",
        default=800.0,
    )
    service_intent: bool = doc_field(
        "also build obs['service_intent']: per observed task, whether a heard agent in "
        "service will get there sooner as its next task (ours, docs/scenario.md; greedy-eta "
        "turns it on); changes nothing else",
        default=False,
    )
    relay_hops: int = doc_field(
        "relayed information (ours, docs/scenario.md): an agent's star graph also holds the "
        "tasks that agents within this many comm_radius hops observe, flagged in "
        "obs['relayed']; 0 = the paper's pure-local observation",
        default=0,
    )
    relay_claims: bool = doc_field(
        "with relay_hops: a relayed slot's obs['claims'] count the agents within "
        "relay_hops + 1 hops (the relaying agents pass on whom they hear flying to the "
        "task), not only the heard ones (ours, docs/scenario.md); changes nothing else",
        default=False,
    )
    deadline_min: float = doc_field("deadline after arrival, lower bound (s)", default=40.0)
    deadline_max: float = doc_field("deadline after arrival, upper bound (s)", default=120.0)
    service_min: float = doc_field("service duration tau_req, lower bound (s)", default=40.0)
    service_max: float = doc_field("service duration tau_req, upper bound (s)", default=80.0)
    energy_capacity: float = doc_field("energy at start (arbitrary units)", default=1.0)
    energy_per_metre: float = doc_field("energy spent per metre flown", default=1e-4)
    ground_when_empty: bool = doc_field(
        "an agent with no energy left stops and takes no tasks", default=False
    )
    reward: str = doc_field(
        "reward preset: 'paper' (eq. 7-10), 'tcr' (ours: w_comp at service start, each "
        "expiry charged w_exp/N to every agent), 'team' (ours: tcr with each start shared "
        "as w_comp/N too), 'team-done' (ours: team paid at completion, not at the start) or "
        "'coop' / 'coop-done' (ours: team / team-done with the distance term shared as "
        "well, so every agent's reward is the team's / N; docs/scenario.md)",
        default="paper",
    )
    w_comp: float = doc_field("completion reward weight omega_comp (eq. 7)", default=1.0)
    w_dist: float = doc_field(
        "distance penalty weight omega_dist, per metre (eq. 7)", default=0.0002
    )
    w_exp: float = doc_field("expiration penalty weight omega_exp (eq. 7)", default=0.5)
    max_obs_tasks: int | None = doc_field(
        "cap on observed tasks per agent (nearest kept, drops counted); None = no cap",
        default=None,
    )
    speed_classes: tuple = doc_field(
        "heterogeneous fleet (ours, docs/scenario.md): [[fraction, v_max, a_max], ...], the "
        "share of the fleet in each speed class (fractions sum to 1, each class's v_max at "
        "most the scenario's); empty = every agent flies with v_max, a_max",
        default=(),
    )
    num_task_types: int = doc_field(
        "capability types (ours, docs/scenario.md): each agent has one of this many types and "
        "each task requires one; only an agent of the required type can serve it; 0 = off",
        default=0,
    )
    radio_loss: float = doc_field(
        "lossy radio (ours, docs/scenario.md): probability that a message (intent or relay) "
        "from one agent to another is lost, drawn per step and link from the episode's seed",
        default=0.0,
    )
    radio_latency: int = doc_field(
        "lossy radio (ours): intent messages (obs['claims']) arrive this many steps after "
        "they are sent; 0 = the same step",
        default=0,
    )

    def __post_init__(self) -> None:
        # in this order: the first failed check is the one reported
        self._check_sizes()
        self._check_numbers()
        self._check_ranges()
        self._check_options()
        self._check_features()

    def _check_sizes(self) -> None:
        need = self.need
        need(
            is_int(self.num_agents) and self.num_agents > 0,
            f"num_agents must be a positive integer, got {self.num_agents!r}",
        )
        need(
            is_int(self.horizon) and self.horizon > 0,
            f"horizon must be a positive integer, got {self.horizon!r}",
        )
        for name in (
            "num_agents", "horizon", "relay_hops", "max_obs_tasks", "num_task_types",
            "radio_latency",
        ):  # fmt: skip
            value = getattr(self, name)
            need(
                not is_int(value) or value <= MAX_INT,
                f"{name} must be at most 2**53, got {value!r}",
            )

    def _check_numbers(self) -> None:
        need = self.need
        for name in (
            "arrival_rate",
            "world_size",
            "dt",
            "v_max",
            "a_max",
            "arrival_radius",
            "obs_radius",
            "comm_radius",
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
            # the kernels run in float32 and square distances: keep every value far from
            # its overflow (~3e38) and its underflow
            need(
                abs(getattr(self, name)) <= MAX_MAGNITUDE,
                f"{name} must be at most {MAX_MAGNITUDE:g} in magnitude, "
                f"got {getattr(self, name)!r}",
            )

    def _check_ranges(self) -> None:
        need = self.need
        need(self.arrival_rate >= 0, f"arrival_rate must be >= 0, got {self.arrival_rate}")
        need(
            self.rate_profile in RATE_PROFILES,
            f"rate_profile must be one of {RATE_PROFILES}, got {self.rate_profile!r}",
        )
        for name in (
            "world_size",
            "dt",
            "v_max",
            "a_max",
            "obs_radius",
            "comm_radius",
            "energy_capacity",
        ):
            need(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
            need(
                getattr(self, name) >= MIN_POSITIVE,
                f"{name} must be >= {MIN_POSITIVE:g}, got {getattr(self, name)}",
            )
        need(self.dt >= MIN_DT, f"dt must be >= {MIN_DT:g} s, got {self.dt}")
        need(self.arrival_radius >= 0, f"arrival_radius must be >= 0, got {self.arrival_radius}")
        need(
            self.energy_per_metre >= 0,
            f"energy_per_metre must be >= 0, got {self.energy_per_metre}",
        )
        need(
            0 < self.deadline_min <= self.deadline_max,
            f"deadline range [deadline_min, deadline_max] = [{self.deadline_min}, "
            f"{self.deadline_max}] is empty or not > 0",
        )
        need(
            0 < self.service_min <= self.service_max,
            f"service range [service_min, service_max] = [{self.service_min}, "
            f"{self.service_max}] is empty or not > 0",
        )

    def _check_options(self) -> None:
        need = self.need
        need(
            self.reward in REWARDS,
            f"reward must be one of {REWARDS}, got {self.reward!r}",
        )
        need(
            isinstance(self.service_intent, bool),
            f"service_intent must be a bool, got {self.service_intent!r}",
        )
        need(
            is_int(self.relay_hops) and self.relay_hops >= 0,
            f"relay_hops must be a non-negative integer, got {self.relay_hops!r}",
        )
        need(
            isinstance(self.relay_claims, bool),
            f"relay_claims must be a bool, got {self.relay_claims!r}",
        )
        need(
            not self.relay_claims or (is_int(self.relay_hops) and self.relay_hops > 0),
            "relay_claims needs relay_hops > 0 (it changes the claims of relayed slots)",
        )
        need(
            isinstance(self.ground_when_empty, bool),
            f"ground_when_empty must be a bool, got {self.ground_when_empty!r}",
        )
        need(
            self.max_obs_tasks is None or (is_int(self.max_obs_tasks) and self.max_obs_tasks > 0),
            f"max_obs_tasks must be None or a positive integer, got {self.max_obs_tasks!r}",
        )

    def _check_features(self) -> None:
        need = self.need
        classes = self.speed_classes
        if isinstance(classes, list):  # TOML and JSON give lists: store tuples (hashable)
            classes = tuple(tuple(c) if isinstance(c, list) else c for c in classes)
            object.__setattr__(self, "speed_classes", classes)
        need(
            isinstance(classes, tuple)
            and all(isinstance(c, tuple) and len(c) == 3 and all(is_num(x) for x in c)
                    for c in classes),
            f"speed_classes must be a list of [fraction, v_max, a_max] numbers, got {classes!r}",
        )  # fmt: skip
        for frac, v, a in classes:
            need(0 < frac <= 1, f"speed_classes: fraction must be in (0, 1], got {frac!r}")
            need(
                MIN_POSITIVE <= v <= self.v_max,
                f"speed_classes: v_max must be in [{MIN_POSITIVE:g}, {self.v_max}] (the "
                f"scenario's v_max, which normalises velocities), got {v!r}",
            )
            need(
                MIN_POSITIVE <= a <= MAX_MAGNITUDE,
                f"speed_classes: a_max must be in [{MIN_POSITIVE:g}, {MAX_MAGNITUDE:g}], got {a!r}",
            )
        total = sum(c[0] for c in classes)
        need(
            not classes or abs(total - 1.0) <= 1e-6,
            f"speed_classes: fractions must sum to 1, got {total!r}",
        )
        need(
            is_int(self.num_task_types) and self.num_task_types >= 0,
            f"num_task_types must be an integer >= 0, got {self.num_task_types!r}",
        )
        need(
            is_num(self.radio_loss) and 0 <= self.radio_loss < 1,
            f"radio_loss must be a probability in [0, 1), got {self.radio_loss!r}",
        )
        need(
            is_int(self.radio_latency) and 0 <= self.radio_latency < self.horizon,
            f"radio_latency must be an integer in [0, horizon), got {self.radio_latency!r}",
        )
        need(
            not (self.service_intent and self.radio),
            "service_intent with a lossy radio (radio_loss or radio_latency) is not supported",
        )

    @property
    def radio(self) -> bool:
        """Whether the lossy radio is on (``radio_loss > 0`` or ``radio_latency > 0``)."""
        return bool(self.radio_loss) or bool(self.radio_latency)

    def features(self) -> frozenset[str]:
        """The scenario features of ours that are on (:data:`FEATURES`): what an allocator
        must declare it handles (``Policy.supports``)."""
        on = {
            "speed_classes": bool(self.speed_classes),
            "task_types": bool(self.num_task_types),
            "radio_loss": bool(self.radio_loss),
            "radio_latency": bool(self.radio_latency),
        }
        return frozenset(name for name, flag in on.items() if flag)

    # -- derived quantities -------------------------------------------------------------
    def rate_at(self, t: float) -> float:
        """Instantaneous arrival rate lambda(t) (tasks/s)."""
        if self.rate_profile == "constant":
            return self.arrival_rate
        return self.arrival_rate * (0.5 + t / (self.horizon * self.dt))

"""A trained actor as an allocator, and the checkpoint format it reads.

:class:`LearnedPolicy` (registered as ``"stagrl"``) loads a checkpoint written by
``stagrl train`` (``stagrl.experiments.train``), rebuilds the actor with the factory
registered for the checkpoint's algorithm, and acts on the local observation only. The
actor is independent of N and K, so a checkpoint trained at N = 30, lambda = 0.6 runs
zero-shot on any other scenario. :class:`MAPPOPolicy` (``"mappo"``) and
:class:`MADDPGPolicy` (``"maddpg"``) are the same class for the MLP baselines' checkpoints
(``stagrl.experiments.train_maddpg`` writes the same format, with ``maddpg`` in place of
``ppo``); their actors are independent of N too (K is zero-padded to the recorded K_pad).

Checkpoint (``torch.save`` of a dict; read with ``weights_only=True``): ``format``,
``format_version``, ``stagrl_version``, ``algo``, ``obs_layout`` (feature widths), the
configs as dicts (``scenario``, ``ppo``, ``actor_config``, ``critic_config``), the state
dicts ``actor``, ``critic``, ``actor_optim``, ``critic_optim``, ``value_norm``, and the run
position ``iteration``, ``env_steps``, ``wall_s``, ``seed``, ``rng``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from stagrl.algorithms import get_algorithm
from stagrl.config import ScenarioConfig
from stagrl.env.observation import CLAIM_FEATURES, obs_layout
from stagrl.models.stgga_packed import PackedSTGGA, packs
from stagrl.policies.base import Policy
from stagrl.zoo import DEFAULT_ZOO, load_zoo

CHECKPOINT_FORMAT = "stagrl-checkpoint"
CHECKPOINT_VERSION = 1
DEFAULT_CHECKPOINT = "checkpoints/stagrl-n30-l0.6.pt"

_SAMPLING_SALT = 7_919_000_000  # keeps action streams apart from the env's own seeds


def repo_root() -> Path:
    """The repository root (the package is installed editable from ``src/``); the current
    directory when this file is not inside a checkout."""
    root = Path(__file__).resolve().parents[3]
    return root if (root / "pyproject.toml").is_file() else Path.cwd()


def zoo_defaults(zoo: Path | None = None) -> dict[str, str]:
    """``{allocator: "checkpoints/FILE"}``: each allocator's default checkpoint, the model
    of ``zoo`` (default ``checkpoints/zoo.toml`` under the repository root) named after it;
    ``{}`` when there is no zoo (an install without the checkpoints)."""
    path = zoo if zoo is not None else repo_root() / DEFAULT_ZOO
    try:
        entries = load_zoo(path)
    except OSError:
        return {}
    folder = Path(DEFAULT_CHECKPOINT).parent.as_posix()
    return {e.policy: f"{folder}/{e.file}" for e in entries if e.name == e.policy}


def resolve_checkpoint(path: str | Path | None, default: str = DEFAULT_CHECKPOINT) -> Path:
    """``None``: ``default`` (:data:`DEFAULT_CHECKPOINT`) under the repository root.
    Otherwise ``path`` as given when it is absolute or exists from the current directory,
    else relative to the repository root."""
    if path is None:
        return repo_root() / default
    p = Path(path).expanduser()
    if p.is_absolute() or p.exists():
        return p
    return repo_root() / p


def read_checkpoint(path: str | Path, algo: str | None = None) -> dict[str, Any]:
    """Load and check a checkpoint: ``ValueError`` (one line) when it is missing, corrupt,
    of another format, algorithm (when ``algo`` is given) or observation layout."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"checkpoint {p} not found (train one with `stagrl train`)")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling / zip / EOF error means a corrupt file
        raise ValueError(
            f"checkpoint {p} is corrupt or not a torch file ({type(exc).__name__})"
        ) from exc
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {p} is not a {CHECKPOINT_FORMAT} file")
    if data.get("format_version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"checkpoint {p} has format version {data.get('format_version')!r}, "
            f"expected {CHECKPOINT_VERSION}"
        )
    check_fields(data, p, ACTOR_FIELDS)
    if algo is not None and data.get("algo") != algo:
        raise ValueError(f"checkpoint {p} is for algorithm {data.get('algo')!r}, not {algo!r}")
    layout = data.get("obs_layout")
    if isinstance(layout, dict) and "claims" not in layout:
        # written before obs["claims"] existed: such actors never read it (intent=False)
        layout = {**layout, "claims": CLAIM_FEATURES}
        data["actor_config"] = {"intent": False, **data.get("actor_config", {})}
    if layout != obs_layout():
        raise ValueError(
            f"checkpoint {p} was built for observation layout {data.get('obs_layout')}, "
            f"this version has {obs_layout()}"
        )
    return data


def check_fields(data: dict[str, Any], path: str | Path, wanted: dict[str, Any]) -> None:
    """``ValueError`` naming the first field of ``wanted`` (name -> type or types) that
    the checkpoint dict ``data`` lacks or holds with another type."""
    for key, kind in wanted.items():
        if key not in data:
            raise ValueError(f"checkpoint {path} lacks the field {key!r}")
        value = data[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
            raise ValueError(
                f"checkpoint {path}: field {key!r} must be a {names}, got {type(value).__name__}"
            )


# the fields an actor is rebuilt from, and those a resumed run needs besides
ACTOR_FIELDS: dict[str, Any] = {
    "algo": str, "obs_layout": dict, "actor_config": dict, "scenario": dict, "actor": dict,
}  # fmt: skip
RUN_FIELDS: dict[str, Any] = {
    "seed": int, "iteration": int, "env_steps": int, "wall_s": (int, float),
    "critic_config": dict, "critic": dict,
}  # fmt: skip


def build_actor(data: dict[str, Any], source: str = "checkpoint") -> nn.Module:
    """The actor of a checkpoint dict, weights loaded, in eval mode; its size is checked
    against the memory limit (:mod:`stagrl.limits`) before it is built."""
    from stagrl.limits import check_memory, count_parameters

    spec = get_algorithm(data["algo"])
    try:
        actor_cfg = spec.actor_config.from_dict(data["actor_config"])
        scenario = ScenarioConfig.from_dict(data["scenario"])
        count, _ = count_parameters(lambda: spec.make_actor(actor_cfg, scenario))
        check_memory({f"the actor_config of {source}": 4 * count}, f"the actor of {source}")
        actor = spec.make_actor(actor_cfg, scenario)
        actor.load_state_dict(data["actor"])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"{source} does not match its actor: {text}") from exc
    return actor.eval()


class ActorPolicy(Policy):
    """A live actor as a decentralised allocator: its greedy (or sampled) action per agent
    on the local observation. The recurrent state is kept across :meth:`act` calls and
    cleared by :meth:`reset`; it is rebuilt whenever the batch shape changes. ``name``
    labels it (progress bars) as the registered policy it stands for."""

    learned = True
    mode = "local"

    def __init__(
        self,
        config: ScenarioConfig,
        actor: nn.Module,
        deterministic: bool = True,
        name: str | None = None,
        packed: bool = True,
    ) -> None:
        super().__init__(config)
        if not isinstance(deterministic, bool):
            raise ValueError(f"deterministic must be a bool, got {deterministic!r}")
        if not isinstance(packed, bool):
            raise ValueError(f"packed must be a bool, got {packed!r}")
        if name is not None:
            self.name = name
        self.actor = actor
        self.deterministic = deterministic
        # the packed inference step (models/stgga_packed.py) where it applies; the
        # reference forward otherwise (MLP actors, the zero-padding ablation)
        self.packed = packed and packs(actor)
        self._step: PackedSTGGA | None = None
        self.checkpoint: Path | None = None
        # the observation options the actor was trained with (ours: relayed information)
        self._relay = {"relay_hops": config.relay_hops, "relay_claims": config.relay_claims}
        self._state: dict[str, torch.Tensor] | None = None
        self._shape: tuple[int, int] | None = None

    def env_config(self, config: ScenarioConfig) -> ScenarioConfig:
        """``config`` with each relay option the actor was trained with that ``config``
        lacks (ours: ``ScenarioConfig.relay_hops``, ``relay_claims``): a ``config`` that
        already relays still gets the relayed intent the actor reads."""
        missing = {k: v for k, v in self._relay.items() if v and not getattr(config, k)}
        return config.replace(**missing) if missing else config

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        self._state = None
        # folded from the actor's current weights (a live actor changes during training)
        self._step = PackedSTGGA(self.actor) if self.packed else None
        seeds = list(range(num_envs)) if seeds is None else list(seeds)
        if len(seeds) != num_envs:
            raise ValueError(f"expected {num_envs} seeds, got {len(seeds)}")
        # one stream per episode, so sampled actions do not depend on the batch
        self._gens = [torch.Generator().manual_seed(_SAMPLING_SALT + s) for s in seeds]

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        e, n = obs["agent"].shape[:2]
        if self.packed and self._step is None:
            self._step = PackedSTGGA(self.actor)
        model = self._step if self.packed else self.actor
        if self._state is None or self._shape != (e, n):
            self._state, self._shape = model.initial_state(e, n), (e, n)
        with torch.inference_mode():
            if self.packed:
                logits, self._state = self._step.step(obs, self._state)  # [E, N, K+1]
            else:
                logits, self._state, _ = self.actor(obs, self._state)  # [E, N, K+1]
        if self.deterministic:
            return logits.argmax(-1)  # [E, N]
        if len(getattr(self, "_gens", ())) != e:
            self.reset(e)
        # inverse-CDF sampling with N uniforms per episode and step: padding slots have
        # probability 0, so the draw does not depend on the batch's padding width
        u = torch.stack([torch.rand(n, generator=g) for g in self._gens])  # [E, N]
        cdf = torch.softmax(logits, -1).cumsum(-1)  # [E, N, K+1]
        pick = torch.searchsorted(cdf, u.unsqueeze(-1)).squeeze(-1)  # [E, N]
        last = obs["action_mask"].sum(-1) - 1  # highest legal action (slots are left-aligned)
        return torch.minimum(pick, last)  # guards u above a cdf that rounds below 1


class LearnedPolicy(ActorPolicy):
    """Decentralised trained allocator: the :class:`ActorPolicy` of a checkpoint's actor.

    ``checkpoint`` defaults to ``default_checkpoint``, resolved against the repository
    root: the zoo model named after the allocator (:func:`zoo_defaults`, set by the
    registry in ``stagrl.policies``; None when the zoo lists none). ``paper_label``,
    ``cost`` and ``default_checkpoint`` are the metadata tables and sweeps read."""

    name = "stagrl"
    paper_label = "STA-GRL"
    cost = 6.0
    algo = "stagrl"  # the checkpoint's algorithm (ALGORITHMS key)
    default_checkpoint: str | None = DEFAULT_CHECKPOINT  # the registry's: from the zoo
    description = "STA-GRL: trained STGGA actor (decentralised, local observations)"

    def __init__(
        self,
        config: ScenarioConfig,
        checkpoint: str | Path | None = None,
        deterministic: bool = True,
        packed: bool = True,
    ) -> None:
        if checkpoint is None and self.default_checkpoint is None:
            raise ValueError(
                f"{self.name} has no default checkpoint (checkpoints/zoo.toml lists no model "
                f"named {self.name!r}); pass one with --checkpoint"
            )
        path = resolve_checkpoint(checkpoint, self.default_checkpoint)
        data = read_checkpoint(path, algo=self.algo)
        actor = build_actor(data, f"checkpoint {path}")
        super().__init__(config, actor, deterministic, packed=packed)
        self.checkpoint = path
        scenario = data.get("scenario", {})
        self._relay = {
            "relay_hops": int(scenario.get("relay_hops", 0)),
            "relay_claims": bool(scenario.get("relay_claims", False)),
        }

    @classmethod
    def available(cls) -> bool:
        """True when the default checkpoint exists."""
        default = cls.default_checkpoint
        return default is not None and resolve_checkpoint(None, default).is_file()

    @classmethod
    def from_actor(
        cls, config: ScenarioConfig, actor: nn.Module, deterministic: bool = True
    ) -> ActorPolicy:
        """Wrap a live actor (used for evaluation during training)."""
        return ActorPolicy(config, actor, deterministic, name=cls.name)


class STAGRLOursPolicy(LearnedPolicy):
    """STA-GRL trained with our recipe (``stagrl train stagrl --recipe ours``: neighbour
    intent and slack inputs, a residual policy over least-slack, the ``team`` reward, a
    critic that sees each choice, imitation warm start)."""

    name = "stagrl-ours"
    paper_label = None
    description = "STA-GRL, our recipe (docs/training-notes.md, Recipes)"
    experimental = True  # superseded by stagrl-relay and stagrl-complete


class STAGRLRelayPolicy(LearnedPolicy):
    """STA-GRL trained with our recipe on relayed information, first come first served
    (``--recipe ours-relay-fcfs``: ``relay_hops = 1`` with relayed intent, the actor reads
    the relayed flag and never takes a claimed task; the env it runs in gets the relay
    options from the checkpoint)."""

    name = "stagrl-relay"
    paper_label = None
    table_label = "STA-GRL, ours, expiry-priced"
    description = "STA-GRL, our recipe with tasks and intent relayed over one hop (ours)"


class STAGRLCompletePolicy(LearnedPolicy):
    """STA-GRL on the recipe that meets both targets (``--recipe ours-relay-complete``):
    relayed information first come first served, the clock, a residual policy over
    least-cost-reach that may not idle where the rule works, the team reward shared in full
    and paid at completion with no expiry penalty (``coop-done``, ``w_exp = 0``)."""

    name = "stagrl-complete"
    paper_label = None
    table_label = "STA-GRL, ours"
    description = "STA-GRL, our recipe paid per completed task (ours-relay-complete; ours)"


class STAGRLFinishPolicy(LearnedPolicy):
    """``stagrl-relay`` with the clock (``--recipe ours-relay-finish``): the actor also sees
    which slots it can finish before the horizon (``obs["time_left"]``), and its prior
    follows ``least-slack-finish``."""

    name = "stagrl-finish"
    paper_label = None
    table_label = "STA-GRL, ours, with the clock"
    description = "STA-GRL, stagrl-relay's recipe with the time to the horizon (ours)"
    experimental = True  # superseded by stagrl-complete


class STAGRLGeneralistPolicy(LearnedPolicy):
    """STA-GRL trained on many fleet sizes and rates (``stagrl train stagrl
    --agents-range 20 60 --rate-range 0.4 1.0``): one checkpoint for every cell of Tables 2
    and 3 (checkpoints/README.md says which recipe and selection)."""

    name = "stagrl-generalist"
    paper_label = None
    table_label = "STA-GRL, ours, generalist"
    description = "STA-GRL, one policy trained on N in [20, 60], lambda in [0.4, 1.0] (ours)"


class STAGRLPaperPolicy(LearnedPolicy):
    """STA-GRL trained with the paper's recipe (``--recipe paper``: the paper's
    observation, eq. 7-10 reward, critic and per-step GAE)."""

    name = "stagrl-paper"
    paper_label = None
    table_label = "STA-GRL, paper's recipe"
    description = "STA-GRL, the paper's recipe (observation, reward, training)"


class MAPPOPolicy(LearnedPolicy):
    """MAPPO baseline (section 4.2): trained zero-padded MLP actor, argmax (or sampled)."""

    name = "mappo"
    paper_label = "MAPPO"
    cost = 4.0
    algo = "mappo"
    description = "MAPPO: trained zero-padded MLP actor (decentralised, local observations)"


class MADDPGPolicy(LearnedPolicy):
    """MADDPG baseline (section 4.2): the deterministic actor's output mapped to a task
    index by argmax (``deterministic=False`` samples it: Gumbel-max, as in training)."""

    name = "maddpg"
    paper_label = "MADDPG"
    cost = 4.0
    algo = "maddpg"
    description = "MADDPG: trained zero-padded MLP actor, argmax over its output"

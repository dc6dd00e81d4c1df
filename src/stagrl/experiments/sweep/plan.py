"""The sweep's plan: which cells each table needs, checked before any episode runs.

A *cell* is one allocator on one scenario (N, lambda) over the episodes ``seed .. seed +
episodes - 1``; a *row* is a table line: a cell to run, or the reason it cannot run.
Tables 2 and 3 are grids (allocators x scenarios, :data:`GRIDS`) planned by
:func:`plan_grid`; Table 4 is the ablation variants at one scenario (:func:`plan_table4`).
One :class:`Planner` serves them all, so a (policy, options) pair is built and its
checkpoint hashed once, and a cell two tables share is one cell (the sweep runs it once).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stagrl.config import ScenarioConfig
from stagrl.experiments.evaluate import episodes_for, paper_results
from stagrl.experiments.sweep.files import display, one_line, sha256_file
from stagrl.policies import POLICIES, make_policy
from stagrl.policies.learned import LearnedPolicy, read_checkpoint

TABLES = ("table2", "table3", "table4")
# Tables 2 and 3 rows, in table order (paper labels: ``Policy.paper_label``)
TABLE_ROWS = (
    "hungarian",
    "greedy",
    "maddpg",
    "mappo",
    "stagrl",
    "stagrl-paper",
    "stagrl-complete",
    "stagrl-relay",
    "stagrl-generalist",
    "stagrl-auction",
    "stagrl-match",
    "greedy-intent",
    "greedy-eta",
    "hungarian-dl",
    "hungarian-eta",
    "least-cost-reach",
    "least-cost-reach-cover",
    "auction-cover",
    "match",
    "match-cover",
    "cbba",
    "clairvoyant",
    "clairvoyant-finish",
)
TABLE2_AGENTS, TABLE2_RATES = 30, (0.4, 0.6, 0.8, 1.0)  # Table 2 (+ section 4.4's 1.0)
TABLE3_AGENTS, TABLE3_RATE = (20, 30, 40, 50, 60), 0.8  # Table 3
TABLE4_AGENTS, TABLE4_RATE = 30, 0.6  # Table 4
# the grid tables: their scenarios (N, lambda), in table order
GRIDS: dict[str, tuple[tuple[int, float], ...]] = {
    "table2": tuple((TABLE2_AGENTS, rate) for rate in TABLE2_RATES),
    "table3": tuple((n, TABLE3_RATE) for n in TABLE3_AGENTS),
}
# scenario options that only add an observation key: left out of a cell's spec while off,
# so cells cached before the option existed stay valid (they change no metric)
_OBSERVATION_ONLY = ("service_intent", "relay_hops", "relay_claims")
# the scenario features (ours), off by default: a cell without them keeps its identity
_FEATURE_FIELDS = ("speed_classes", "num_task_types", "radio_loss", "radio_latency")


def paper_label(name: str) -> str | None:
    """The paper's name for allocator ``name`` (None: not in the paper or not registered)."""
    return POLICIES[name].paper_label if name in POLICIES else None


# (registry name, paper label) of the Tables 2 and 3 rows
ALLOCATORS: tuple[tuple[str, str | None], ...] = tuple((n, paper_label(n)) for n in TABLE_ROWS)


@dataclass
class Cell:
    """One allocator on one scenario over ``episodes`` seeds from ``seed``."""

    key: str
    policy: str
    config: ScenarioConfig
    kwargs: dict[str, Any]
    episodes: int
    seed: int
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None

    def spec(self) -> dict[str, Any]:
        """What a cell file must match to be reused (the checkpoint by hash, not path)."""
        opts = {k: v for k, v in self.kwargs.items() if k != "checkpoint"}
        config = self.config.to_dict()
        for key in _OBSERVATION_ONLY + _FEATURE_FIELDS:
            if not config.get(key, True):
                del config[key]
        return {
            "policy": self.policy,
            "config": config,
            "seed": self.seed,
            "episodes": self.episodes,
            "options": opts,
            "checkpoint_sha256": self.checkpoint_sha256,
        }

    def ident(self) -> str:
        return json.dumps(self.spec(), sort_keys=True)


@dataclass
class Row:
    """A table row: a cell to run, or the reason it cannot run."""

    name: str  # registry name (table 2/3) or ablation variant (table 4)
    label: str
    config: ScenarioConfig
    cell: Cell | None = None
    reason: str | None = None
    result: dict[str, Any] | None = None  # filled after the sweep
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Setup:
    kwargs: dict[str, Any]
    checkpoint: str | None
    sha: str | None
    reason: str | None


class Planner:
    """Builds each (policy, options) once to check it and hash its checkpoint.

    A planner that takes seconds per episode (``Policy.slow``) gets the first
    ``offline_episodes`` episodes of each cell only (:func:`~stagrl.experiments.evaluate.
    episodes_for`); ``notices`` collects one line per allocator that cannot run;
    ``offline_options`` are merged into every OR-Tools planner's options (``--quick``: a
    short search, :data:`QUICK_OFFLINE_OPTIONS`)."""

    def __init__(
        self,
        episodes: int,
        seed: int,
        notices: list[str],
        offline_episodes: int | None = None,
        offline_options: dict[str, Any] | None = None,
    ) -> None:
        self.episodes, self.seed, self.notices = episodes, seed, notices
        self.offline_episodes = offline_episodes
        self.offline_options = dict(offline_options or {})
        self._cache: dict[str, _Setup] = {}
        self._noticed: set[str] = set()

    def setup(self, name: str, config: ScenarioConfig, kwargs: dict[str, Any]) -> _Setup:
        if name in POLICIES and POLICIES[name].offline:
            kwargs = {**kwargs, **self.offline_options}
        ident = json.dumps([name, kwargs], sort_keys=True)
        if ident in self._cache:
            return self._cache[ident]
        reason = checkpoint = sha = None
        if name not in POLICIES:
            reason = f"{name!r} is not in this version's policy registry"
        else:
            try:
                policy = make_policy(name, config, **kwargs)
                path = getattr(policy, "checkpoint", None)
                if path is not None and Path(path).is_file():
                    checkpoint, sha = str(Path(path).resolve()), sha256_file(path)
            except ValueError as exc:
                reason = one_line(exc)
        kw = dict(kwargs)
        if checkpoint is not None:
            kw["checkpoint"] = checkpoint
        out = self._cache[ident] = _Setup(kw, checkpoint, sha, reason)
        return out

    def row(
        self, key: str, name: str, label: str, config: ScenarioConfig, kwargs: dict[str, Any]
    ) -> Row:
        s = self.setup(name, config, kwargs)
        row = Row(name=name, label=label, config=config)
        if s.reason is not None:
            row.reason = s.reason
            if s.reason not in self._noticed:
                self._noticed.add(s.reason)
                self.notices.append(f"{label}: not available: {s.reason}")
            return row
        episodes = episodes_for(name, self.episodes, self.offline_episodes)
        row.cell = Cell(key, name, config, s.kwargs, episodes, self.seed, s.checkpoint, s.sha)
        return row


# the ceilings' options in the tables (docs/studies/01-ladder.md): the search starts from
# the routes the best online allocator executed, one step is added to each hop of the travel
# model (the arrive controller needs 0 or 1 more), and a search the time limit cut is
# continued once from its own plan
CEILINGS = ("clairvoyant", "clairvoyant-finish")
CEILING_OPTIONS: dict[str, Any] = {"warm_start": "match-cover", "hop_margin": 1, "refine": 1}
# --quick (a smoke run): the OR-Tools planners search briefly (their cells are not pinned)
QUICK_OFFLINE_OPTIONS: dict[str, Any] = {"time_limit": 0.2}


def sweep_options(name: str, checkpoint: Path) -> dict[str, Any]:
    """Constructor options of allocator ``name`` in the sweep: the STA-GRL rows use
    ``checkpoint`` (``--checkpoint``), other learned policies their own default, all argmax
    actions; an offline planner runs single-process (the sweep's own workers parallelise)."""
    if name == LearnedPolicy.name:
        return {"checkpoint": str(checkpoint), "deterministic": True}
    if name in POLICIES and POLICIES[name].learned:
        return {"deterministic": True}
    if name in CEILINGS:
        return {"workers": 1, "progress": False, **CEILING_OPTIONS}
    if name in POLICIES and POLICIES[name].offline:
        return {"workers": 1, "progress": False}
    return {}


def _label(name: str, label: str | None) -> str:
    """``label (name)``: the paper's label, else ours (``Policy.table_label``), else name."""
    text = label or (POLICIES[name].table_label if name in POLICIES else None)
    return f"{text} ({name})" if text else name


def _allocators(policies: Sequence[str] | None) -> list[tuple[str, str | None]]:
    if policies is None:
        return list(ALLOCATORS)
    return [(n, paper_label(n)) for n in dict.fromkeys(policies)]


def cell_key(name: str, num_agents: int, rate: float) -> str:
    return f"{name}-n{num_agents}-l{rate:g}"


def plan_grid(
    p: Planner,
    scenarios: Sequence[tuple[int, float]],
    ckpt: Path,
    policies: Sequence[str] | None,
) -> list[Row]:
    """The rows of a grid table: every allocator (``policies``; default :data:`ALLOCATORS`)
    on each scenario (N, lambda), scenario by scenario."""
    rows = []
    for n, rate in scenarios:
        cfg = ScenarioConfig(num_agents=n, arrival_rate=rate)
        for name, label in _allocators(policies):
            key = cell_key(name, n, rate)
            rows.append(p.row(key, name, _label(name, label), cfg, sweep_options(name, ckpt)))
    return rows


def ablation_checkpoint(ckpt_dir: Path, ablation: str) -> Path:
    return ckpt_dir / f"stagrl-{ablation}-n{TABLE4_AGENTS}-l{TABLE4_RATE:g}.pt"


def _check_ablation(path: Path, ablation: str) -> str | None:
    """Why ``path`` is not a checkpoint of ``ablation`` (None when it is)."""
    from stagrl.experiments.train import ABLATIONS

    if not path.is_file():
        return (
            f"no checkpoint {display(path)} (train it with `stagrl train stagrl --ablation "
            f"{ablation} --agents {TABLE4_AGENTS} --rate {TABLE4_RATE:g}`)"
        )
    try:
        data = read_checkpoint(path, algo="stagrl")
    except ValueError as exc:
        return one_line(exc)
    which, changes = ABLATIONS[ablation]
    stored = data.get(f"{which}_config") or {}
    wrong = {k: stored.get(k) for k, v in changes.items() if stored.get(k) != v}
    if wrong:
        return f"checkpoint {display(path)} is not the {ablation} ablation ({which} {wrong})"
    return None


# Table 4 on our recipes: each learner of ours and the ablations that apply to it, each over
# OURS_SEEDS training seeds (no-edges does not apply: the relayed flag is an edge feature;
# nor no-intent: the recipes' prior and their claimed-slot mask read the claims)
@dataclass(frozen=True)
class OursRecipe:
    """One block of Table 4 on our recipes: its rows are ``<key>-<variant>-s<seed>``, run
    as the allocator ``policy`` with the checkpoint
    ``<policy>[-<ablation>]-n30-l0.6[-s<seed>].pt`` (checkpoints/README.md)."""

    key: str
    policy: str
    recipe: str  # how the block's heading names the training recipe


OURS_RECIPES = (
    OursRecipe("ours", "stagrl-relay", "`ours-relay-fcfs` with the learning rate annealed"),
    OursRecipe("complete", "stagrl-complete", "`ours-relay-complete`, the shipped learner"),
)
OURS_ABLATIONS = ("no-gate", "standard-gcn", "zero-padding")
OURS_SEEDS = (0, 1, 2)


def seed_stem(stem: str, seed: int) -> str:
    """The file stem of training seed ``seed`` of a shipped run: ``stem`` for seed 0,
    ``stem-s<seed>`` for the others (checkpoints/README.md)."""
    return stem if seed == 0 else f"{stem}-s{seed}"


def ours_checkpoint(ckpt_dir: Path, variant: str, seed: int, policy: str) -> Path:
    """``<policy>[-<ablation>]-n30-l0.6[-s<seed>].pt`` (seed 0 has no suffix)."""
    name = policy if variant == "full" else f"{policy}-{variant}"
    return ckpt_dir / f"{seed_stem(cell_key(name, TABLE4_AGENTS, TABLE4_RATE), seed)}.pt"


def _table4_paper_rows() -> Callable[[str], tuple[dict[str, Any] | None, str]]:
    """variant -> (the paper's Table 4 row or None, its description)."""
    paper = paper_results()["table4"]
    by_ablation = {v: k for k, v in paper.get("ablation_names", {}).items()}
    paper_rows = {r["variant"]: r for r in paper["rows"]}

    def lookup(variant: str) -> tuple[dict[str, Any] | None, str]:
        row = paper_rows.get("full" if variant == "full" else by_ablation.get(variant, ""))
        return row, row["description"] if row else f"{variant} (ours, not in the paper)"

    return lookup


def plan_table4(p: Planner, ckpt: Path, ckpt_dir: Path) -> list[Row]:
    """Table 4's rows: the full model, then each ablation whose checkpoint is present (the
    first recipe, one seed each); then :func:`plan_table4_ours`."""
    from stagrl.experiments.train import ABLATIONS

    cfg = ScenarioConfig(num_agents=TABLE4_AGENTS, arrival_rate=TABLE4_RATE)
    paper_row = _table4_paper_rows()
    rows = []
    for variant in ("full", *ABLATIONS):
        paper, desc = paper_row(variant)
        if variant == "full":
            # the full model trained with the ablations' budget, when shipped apart
            same_budget = ckpt_dir / f"stagrl-full-n{TABLE4_AGENTS}-l{TABLE4_RATE:g}.pt"
            full = same_budget if same_budget.is_file() else ckpt
            row = p.row(full.stem, "stagrl", "full", cfg, sweep_options("stagrl", full))
        else:
            path = ablation_checkpoint(ckpt_dir, variant)
            reason = _check_ablation(path, variant)
            if reason is None:
                kwargs = {"checkpoint": str(path), "deterministic": True}
                key = f"stagrl-{variant}-n{TABLE4_AGENTS}-l{TABLE4_RATE:g}"
                row = p.row(key, "stagrl", variant, cfg, kwargs)
            else:
                row = Row(name="stagrl", label=variant, config=cfg, reason=reason)
                p.notices.append(f"table4 {variant}: not available: {reason}")
        row.name = variant
        row.extra = {"description": desc, "paper": paper}
        rows.append(row)
    return rows + plan_table4_ours(p, ckpt_dir)


def plan_table4_ours(p: Planner, ckpt_dir: Path) -> list[Row]:
    """Table 4 on our recipes: per :data:`OURS_RECIPES` block one row per (variant,
    training seed), named ``<key>-<variant>-s<seed>``, run as the block's allocator with
    that checkpoint (so each full model's seed 0 is its Table 2 cell)."""
    cfg = ScenarioConfig(num_agents=TABLE4_AGENTS, arrival_rate=TABLE4_RATE)
    paper_row = _table4_paper_rows()
    rows = []
    for recipe in OURS_RECIPES:
        for variant in ("full", *OURS_ABLATIONS):
            paper, desc = paper_row(variant)
            missing: list[str] = []
            for seed in OURS_SEEDS:
                path = ours_checkpoint(ckpt_dir, variant, seed, recipe.policy)
                label = f"{recipe.key} {variant}, seed {seed}"
                if not path.is_file():
                    reason = (
                        f"no checkpoint {display(path)} (checkpoints/README.md gives the command)"
                    )
                else:
                    reason = None if variant == "full" else _check_ablation(path, variant)
                if reason is None:
                    kwargs = {"checkpoint": str(path), "deterministic": True}
                    row = p.row(path.stem, recipe.policy, label, cfg, kwargs)
                else:
                    row = Row(name=recipe.policy, label=label, config=cfg, reason=reason)
                    missing.append(f"seed {seed}: {reason}")
                row.name = f"{recipe.key}-{variant}-s{seed}"
                row.extra = {
                    "description": desc,
                    "paper": paper,
                    "recipe": recipe.key,
                    "variant": variant,
                    "seed": seed,
                }
                rows.append(row)
            if missing:
                p.notices.append(
                    f"table4 {recipe.key} {variant}: not available: {'; '.join(missing)}"
                )
    return rows


def plan_tables(
    tables: Sequence[str],
    p: Planner,
    ckpt: Path,
    ckpt_dir: Path,
    policies: Sequence[str] | None = None,
) -> dict[str, list[Row]]:
    """The rows of each requested table (in :data:`TABLES` order), all from one planner."""
    out: dict[str, list[Row]] = {}
    for table in TABLES:
        if table not in tables:
            continue
        if table in GRIDS:
            out[table] = plan_grid(p, GRIDS[table], ckpt, policies)
        else:
            out[table] = plan_table4(p, ckpt, ckpt_dir)
    return out

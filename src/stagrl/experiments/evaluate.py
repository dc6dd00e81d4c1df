"""Rank allocators on held-out episodes and set the numbers beside the paper's.

One loop (:func:`run_episodes`) serves every allocator, heuristic or learned, because they
share :class:`stagrl.policies.Policy`. Episode ``seed + i`` is a pure function of its seed,
so per-episode results do not depend on ``num_envs`` or on which batch an episode ran in.

- :func:`evaluate`: per-policy per-episode metrics plus :func:`~stagrl.env.metrics.summarize`
  aggregates (mean and 95% Student-t CI).
- :func:`format_table`: the comparison table, with the paper's Table 2 / Table 3 numbers
  (``stagrl/data/paper_results.json``) where the paper has them.
- :func:`results_payload` / :func:`write_json`: the ``--json`` record, written atomically:
  results in a canonical form (:func:`canonical_json`, :func:`results_sha256`), run
  metadata (time, argv, wall seconds) apart under ``"run"``.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.env.metrics import summarize
from stagrl.policies import POLICIES, Policy, apply, make_policy
from stagrl.policies.base import check_supports
from stagrl.utils import atomic_write

# Evaluation episodes use seeds EVAL_SEED, EVAL_SEED + 1, ...; training uses seeds below
# EVAL_SEED, so no policy is ever evaluated on an episode it was trained on.
EVAL_SEED = 1_000_000
# the test episodes: the tables' 500 and the fresh 500 after them (docs/results.md); model
# selection during training (RunConfig.keep_best) uses validation seeds from VALID_SEED
TEST_EPISODES = 1_000
VALID_SEED = 2_000_000
OFFLINE_EPISODES = 100  # default episodes of an offline planner in a default comparison

# Metrics shown in the comparison table: (key, header). The paper reports the first three.
TABLE_METRICS = (
    ("tcr", "TCR (%)"),
    ("art", "ART (s)"),
    ("acr", "ACR (%)"),
    ("completion_rate", "completed/arrived (%)"),
    ("on_time_rate", "on time (%)"),
    ("latency", "latency (s)"),
    ("conflict_steps", "conflict steps (%)"),
)
PAPER_METRICS = ("tcr", "art", "acr")

# Fields that may differ from the defaults without making the paper's numbers
# inapplicable: the table axes themselves, and reward weights (they change training, not
# what an allocator does at evaluation).
_NOT_SCENARIO = frozenset({"num_agents", "arrival_rate", "reward", "w_comp", "w_dist", "w_exp"})


# ---------------------------------------------------------------------- running episodes
def _check_count(name: str, value: Any) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


def run_episodes(
    policy: Policy | str,
    config: ScenarioConfig,
    episodes: int,
    seed: int,
    num_envs: int = 250,
    progress: bool | str = True,
) -> dict[str, np.ndarray]:
    """Run episodes ``seed + i`` for ``i = 0 .. episodes - 1`` in batches of ``num_envs``.

    ``policy`` is a :class:`Policy` or a registered name. Returns ``{metric: [episodes]}``
    (float64, episode order = seed order; NaN where a metric is undefined, e.g. TCR of an
    episode in which no task was resolved), with the keys of ``info["episode"]``.
    ``progress``: True, a bar; ``"lines"``, one line per batch of ``num_envs`` episodes on
    stderr (done, ETA, TCR so far) for logs; False, quiet.
    """
    if not isinstance(config, ScenarioConfig):
        raise ValueError(f"config must be a ScenarioConfig, got {type(config).__name__}")
    episodes = _check_count("episodes", episodes)
    num_envs = _check_count("num_envs", num_envs)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(policy, str):
        if policy in POLICIES:  # refused before a checkpoint is loaded
            check_supports(POLICIES[policy], config)
        policy = make_policy(policy, config)
    check_supports(policy, config)  # a feature it does not handle: refused, one line

    chunks: dict[str, list[np.ndarray]] = {}
    bar = tqdm(
        total=episodes * config.horizon,
        desc=policy.name or type(policy).__name__,
        unit="env-step",
        unit_scale=True,
        disable=progress is not True,
        leave=False,
    )
    env_config = policy.env_config(config)  # config itself unless it reads an optional key
    name = policy.name or type(policy).__name__
    t0 = time.perf_counter()
    with bar, torch.inference_mode():
        for start in range(0, episodes, num_envs):
            batch = min(num_envs, episodes - start)
            env = SwarmEnv(env_config, num_envs=batch)
            seeds = [seed + start + e for e in range(batch)]
            obs = env.reset(seeds=seeds)
            policy.reset(batch, seeds)
            for _ in range(config.horizon):
                obs, _reward, done, info = apply(env, policy, obs)
                bar.update(batch)
                if bool(done.all()):
                    break
            if "episode" not in info:
                raise RuntimeError(
                    f"episode did not end after horizon={config.horizon} steps (no info['episode'])"
                )
            for key, value in info["episode"].items():
                chunks.setdefault(key, []).append(value.detach().cpu().double().numpy())
            if progress == "lines":
                _progress_line(name, start + batch, episodes, time.perf_counter() - t0, chunks)
    return {key: np.concatenate(parts) for key, parts in chunks.items()}


def episodes_for(name: str, episodes: int, offline_episodes: int | None) -> int:
    """Episodes of allocator ``name`` in a comparison of ``episodes``: a slow planner
    (``Policy.slow``) runs on the first ``offline_episodes`` only (None: all of them)."""
    if offline_episodes is not None and POLICIES[name].slow:
        return min(episodes, offline_episodes)
    return episodes


def _progress_line(
    name: str, done: int, episodes: int, seconds: float, chunks: Mapping[str, list[np.ndarray]]
) -> None:
    """One line on stderr after each batch (``progress="lines"``: stderr is a log, not a
    terminal): episodes done, elapsed time, ETA and the TCR so far."""
    eta = seconds * (episodes - done) / done
    tcr = np.concatenate(chunks["tcr"]) if "tcr" in chunks else np.array([np.nan])
    mean = float(np.nanmean(tcr)) if np.isfinite(tcr).any() else math.nan
    print(
        f"{name}: {done}/{episodes} episodes, {seconds:.1f} s, ETA {eta:.1f} s; "
        f"TCR so far {mean:.1f}%",
        file=sys.stderr, flush=True,
    )  # fmt: skip


def evaluate(
    policy_names: Sequence[str],
    config: ScenarioConfig,
    episodes: int,
    seed: int = EVAL_SEED,
    num_envs: int = 250,
    progress: bool | str = True,
    policy_kwargs: Mapping[str, Mapping[str, Any]] | None = None,
    offline_episodes: int | None = None,
) -> dict[str, dict[str, Any]]:
    """Evaluate each named allocator on the same episodes (``policy_kwargs[name]`` is
    passed to its constructor, e.g. a learned policy's ``checkpoint``).

    ``offline_episodes``: a planner that takes seconds per episode (``Policy.slow``: the
    OR-Tools planners) runs on the first ``offline_episodes`` episodes only, the same seeds
    as everyone's first ones (:func:`episodes_for`); None: every policy runs ``episodes``.

    Returns ``{name: {"per_episode": {metric: ndarray}, "summary": {metric: {"mean",
    "ci95", "n"}}, "seconds": float, "episodes": int}}`` in the order given (duplicates
    dropped). Every name is checked, and every policy built, before any episode runs.
    """
    names = list(dict.fromkeys(policy_names))
    if not names:
        raise ValueError("expected at least one policy name, got none")
    unknown = [n for n in names if n not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policy {unknown[0]!r}; known: {', '.join(POLICIES)}")
    if offline_episodes is not None:
        _check_count("offline_episodes", offline_episodes)
    for name in names:  # before any is built: a scenario feature it does not handle
        check_supports(POLICIES[name], config)
    kwargs = policy_kwargs or {}
    policies = {name: make_policy(name, config, **kwargs.get(name, {})) for name in names}
    out: dict[str, dict[str, Any]] = {}
    for name, policy in policies.items():
        count = episodes_for(name, episodes, offline_episodes)
        t0 = time.perf_counter()
        per_episode = run_episodes(policy, config, count, seed, num_envs, progress)
        out[name] = {
            "per_episode": per_episode,
            "summary": summarize(per_episode),
            "seconds": time.perf_counter() - t0,
            "episodes": count,
        }
        if hasattr(policy, "plan_metrics"):  # offline planners: the plan's own numbers
            plan = policy.plan_metrics(list(range(seed, seed + count)))
            out[name]["plan"] = {
                "predicted_tcr": float(plan["predicted_tcr"].mean()),
                "solve_seconds": float(plan["solve_seconds"].mean()),
                "hit_time_limit": float(plan["hit_time_limit"].sum()),
                "warm_started": float(plan["warm"].sum()),
            }
        if hasattr(policy, "solver_stats"):  # rolling planners: their re-plans' cost
            out[name]["solver"] = policy.solver_stats()
    return out


# ---------------------------------------------------------------------- the paper's numbers
@lru_cache(maxsize=1)
def paper_results() -> dict[str, Any]:
    """The paper's Tables 2-4 as stored in ``stagrl/data/paper_results.json``."""
    text = resources.files("stagrl").joinpath("data/paper_results.json").read_text("utf-8")
    return json.loads(text)


def paper_differences(config: ScenarioConfig) -> list[str]:
    """Scenario fields where ``config`` leaves the paper's setting (our calibrated defaults)."""
    default = ScenarioConfig().to_dict()
    mine = config.to_dict()
    return [k for k in default if k not in _NOT_SCENARIO and mine[k] != default[k]]


def _lookup(table: Mapping[str, Any], value: float) -> Any:
    for key, entry in table.items():
        if math.isclose(float(key), value, abs_tol=1e-9):
            return entry
    return None


def paper_numbers(policy: str, config: ScenarioConfig) -> dict[str, float]:
    """The paper's ``{tcr, art, acr}`` for ``policy`` in this scenario; ``{}`` if none.

    Table 2 covers N = 30 with lambda in {0.4, 0.6, 0.8}; Table 3 adds TCR only for
    N in {20, ..., 60} at lambda = 0.8. Nothing is returned when other scenario fields
    differ from the paper's setting (:func:`paper_differences`).
    """
    if paper_differences(config):
        return {}
    paper = paper_results()
    t2 = paper["table2"]
    if config.num_agents == t2["num_agents"] and policy in t2["results"]:
        cell = _lookup(t2["results"][policy], config.arrival_rate)
        if cell is not None:
            return {k: float(cell[k]) for k in PAPER_METRICS}
    t3 = paper["table3"]
    if math.isclose(config.arrival_rate, t3["arrival_rate"]) and policy in t3["results"]:
        tcr = t3["results"][policy].get(str(config.num_agents))
        if tcr is not None:
            return {"tcr": float(tcr)}
    return {}


def paper_note(config: ScenarioConfig) -> str:
    """One line saying where the paper columns come from, or why they are empty."""
    diff = paper_differences(config)
    if diff:
        return f"paper: — (this scenario differs from the paper's in {', '.join(diff)})"
    paper = paper_results()
    t2, t3 = paper["table2"], paper["table3"]
    rate, n = config.arrival_rate, config.num_agents
    if n == t2["num_agents"]:
        if any(math.isclose(rate, r) for r in t2["arrival_rates"]):
            return f"paper: Table 2 (N = {n}, λ = {rate:g}, {t2['episodes']} episodes)"
        if any(math.isclose(rate, r) for r in t2["unpublished_arrival_rates"]):
            return f"paper: — (section 4.4 mentions λ = {rate:g}; Table 2 has no numbers for it)"
    if math.isclose(rate, t3["arrival_rate"]) and n in t3["num_agents"]:
        return f"paper: Table 3, TCR only (N = {n}, λ = {rate:g}, {t3['episodes']} episodes)"
    return f"paper: — (no published numbers for N = {n}, λ = {rate:g})"


# ---------------------------------------------------------------------- formatting
def _cell(summary: Mapping[str, float] | None, episodes: int | None) -> str:
    if summary is None or not math.isfinite(summary["mean"]):
        return "—"
    text = f"{summary['mean']:.1f}"
    if math.isfinite(summary["ci95"]):
        text += f" ± {summary['ci95']:.2f}"
    if episodes is not None and summary["n"] < episodes:
        text += f" (n={summary['n']})"
    return text


def format_table(
    results: Mapping[str, Mapping[str, Any]],
    config: ScenarioConfig,
    episodes: int | None = None,
    seed: int | None = None,
) -> str:
    """Markdown table: policy | TCR ± 95% CI | paper | ART ± CI | paper | ACR ± CI | paper |
    completed/arrived ± CI | on time ± CI | latency ± CI | conflict steps ± CI, with "—"
    where the paper has no number.

    ``results`` maps policy names to dicts with a ``"summary"`` as returned by
    :func:`evaluate`. ``episodes`` / ``seed`` only label the header (and flag metrics
    defined on fewer episodes with ``(n=...)``).
    """
    header = ["policy"]
    for key, title in TABLE_METRICS:
        header.append(title)
        if key in PAPER_METRICS:
            header.append("paper")
    rows = [header]
    for name, result in results.items():
        paper = paper_numbers(name, config)
        row = [name]
        for key, _title in TABLE_METRICS:
            row.append(_cell(result["summary"].get(key), episodes))
            if key in PAPER_METRICS:
                row.append(f"{paper[key]:.1f}" if key in paper else "—")
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    title = f"N = {config.num_agents} agents, λ = {config.arrival_rate:g} tasks/s"
    if episodes is not None:
        title += f", {episodes} episodes"
        if seed is not None:
            title += f" (seeds {seed}..{seed + episodes - 1})"
    title += "; mean ± 95% CI"
    out = [title, "", line(header), "| " + " | ".join("-" * w for w in widths) + " |"]
    out += [line(r) for r in rows[1:]]
    out += [
        "",
        paper_note(config),
        "ART: arrival -> service start; latency: arrival -> completion (docs/scenario.md)",
    ]
    return "\n".join(out)


# ---------------------------------------------------------------------- JSON record
def _jsonable(value: Any) -> Any:
    """Plain JSON types; NaN and infinities become ``null`` (strict JSON)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _split_timings(stats: Mapping[str, Any] | None) -> tuple[Any, dict[str, Any]]:
    """``(results, wall-clock timings)`` of a planner's stats: the ``*seconds`` keys are
    the timings."""
    if not stats:
        return stats, {}
    timed = {k: v for k, v in stats.items() if k.endswith("seconds")}
    return {k: v for k, v in stats.items() if k not in timed}, timed


def results_payload(
    results: Mapping[str, Mapping[str, Any]],
    config: ScenarioConfig,
    episodes: int,
    seed: int,
    num_envs: int,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``--json`` record: per-episode and aggregate metrics per policy, the paper's
    numbers where they exist, and everything needed to rerun (config, seeds, version).

    Everything that depends on the run rather than on its inputs (the time it was made,
    wall-clock seconds, the solvers' timings, ``extra`` such as argv) is under the one
    top-level key ``"run"``; the rest, in its canonical form (:func:`canonical_json`), is
    the same bytes for the same inputs, and ``run["results_sha256"]`` is its sha256.
    ``policy_order`` keeps the order the policies ran in (the file's keys are sorted)."""
    from stagrl import __version__

    policies: dict[str, Any] = {}
    seconds: dict[str, Any] = {}
    timings: dict[str, Any] = {}
    for name, result in results.items():
        plan, plan_t = _split_timings(result.get("plan"))
        solver, solver_t = _split_timings(result.get("solver"))
        policies[name] = {
            "summary": result["summary"],
            "paper": paper_numbers(name, config) or None,
            "plan": plan,
            "solver": solver,
            "per_episode": result["per_episode"],
        }
        seconds[name] = result.get("seconds")
        if plan_t or solver_t:
            timings[name] = {**({"plan": plan_t} if plan_t else {}),
                             **({"solver": solver_t} if solver_t else {})}  # fmt: skip
    payload: dict[str, Any] = _jsonable(
        {
            "stagrl_version": __version__,
            "torch_version": torch.__version__,
            "config": config.to_dict(),
            "seed": seed,
            "episodes": episodes,
            "num_envs": num_envs,
            "episode_seeds": [seed, seed + episodes - 1],
            "paper_note": paper_note(config),
            "policy_order": list(results),
            "policies": policies,
        }
    )
    run = {
        "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "seconds": seconds,
        **({"timings": timings} if timings else {}),
        **(extra or {}),
        "results_sha256": results_sha256(payload),
    }
    payload["run"] = _jsonable(run)
    return payload


RUN_KEY = "run"  # the --json record's run metadata: not part of its results


def canonical_json(payload: Mapping[str, Any]) -> str:
    """The results of a ``--json`` record (all but ``"run"``) as canonical JSON: sorted
    keys, no whitespace, strict (no NaN)."""
    results = {k: v for k, v in payload.items() if k != RUN_KEY}
    return json.dumps(results, sort_keys=True, separators=(",", ":"), allow_nan=False)


def results_sha256(payload: Mapping[str, Any]) -> str:
    """sha256 of :func:`canonical_json`: equal for two runs of the same inputs."""
    return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()


def write_json(
    path: str | os.PathLike[str], payload: Mapping[str, Any], sort_keys: bool = False
) -> Path:
    """Write ``payload`` to ``path`` via a temporary file in the same folder and an atomic
    rename, so a reader never sees a half-written file and a failure leaves any old one.
    ``sort_keys``: the stable layout of the ``--json`` record."""
    text = json.dumps(payload, indent=2, allow_nan=False, sort_keys=sort_keys) + "\n"
    return atomic_write(path, lambda fh: fh.write(text))

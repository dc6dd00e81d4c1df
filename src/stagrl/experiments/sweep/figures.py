"""The sweep's figures: Figure 1 (training return curves of MADDPG, MAPPO and STA-GRL
from the logs committed beside their checkpoints) and Figure 2 (one agent's attention to
three tasks over an execution window of a real episode, ``fig2.png`` + ``fig2.csv``)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.env.tasks import EXPIRED
from stagrl.experiments.evaluate import EVAL_SEED, VALID_SEED, _jsonable, run_episodes
from stagrl.experiments.sweep.files import display, sha256_file
from stagrl.experiments.sweep.plan import (
    TABLE4_AGENTS,
    TABLE4_RATE,
    paper_label,
    seed_stem,
)
from stagrl.experiments.sweep.tables import num, write_csv
from stagrl.policies import POLICIES, make_policy

# Figure 1: the learned allocators with a training log, by registry name (= algorithm)
FIG1_ALGOS: tuple[tuple[str, str | None], ...] = tuple(
    (algo, paper_label(algo)) for algo in ("maddpg", "mappo", "stagrl")
)
FIG2_AGENTS, FIG2_RATE, FIG2_WINDOW = 30, 0.6, 60  # Figure 2
# Figure 1 with seed bands (fig1-seeds.png): (label, the checkpoint stem of seed 0 (seed s:
# stem-s<s>), the first seed of the episodes its log evaluates), from our recipes' STA-GRL
# and the MLP baselines on the inputs of stagrl-relay; the shipped learner's runs evaluated
# on validation episodes, the others on test episodes
FIG1_SEED_GROUPS: tuple[tuple[str, str, int], ...] = (
    (
        "STA-GRL, ours (stagrl-complete), validation episodes",
        "stagrl-complete-n30-l0.6",
        VALID_SEED,
    ),
    ("STA-GRL, ours, expiry-priced (stagrl-relay)", "stagrl-relay-n30-l0.6", EVAL_SEED),
    ("MAPPO on stagrl-relay's inputs", "mappo-fcfs-n30-l0.6", EVAL_SEED),
    ("MADDPG on stagrl-relay's inputs", "maddpg-fcfs-n30-l0.6", EVAL_SEED),
    ("MADDPG on stagrl-relay's inputs, imitation start", "maddpg-fcfs-bc-n30-l0.6", EVAL_SEED),
    ("STA-GRL, paper's recipe (retrained)", "stagrl-paper-retrain-n30-l0.6", EVAL_SEED),
)
FIG1_SEEDS = (0, 1, 2)
# its reference lines: this allocator at N = 30, lambda = 0.6 on the episodes the training
# logs evaluate (--eval-episodes 32 from each group's first seed)
FIG1_REFERENCE, FIG1_EVAL_EPISODES = "hungarian-dl", 32


# ---------------------------------------------------------------------- Figure 1
def training_log(checkpoint: Path) -> Path | None:
    """The training log committed beside a checkpoint: ``<stem>.progress.csv`` (the copy in
    checkpoints/), else ``progress.csv`` in the checkpoint's folder (a run folder)."""
    for cand in (checkpoint.with_suffix(".progress.csv"), checkpoint.parent / "progress.csv"):
        if cand.is_file():
            return cand
    return None


def _log_mismatch(checkpoint: Path, log: Path) -> str | None:
    """Why ``log`` looks like the log of another run than ``checkpoint`` (None if it fits)."""
    if not checkpoint.is_file():
        return None
    try:
        it = torch.load(checkpoint, map_location="cpu", weights_only=True).get("iteration")
        last = int(np.nanmax(read_progress_iterations(log)))
    except Exception:  # a log or checkpoint we cannot read says nothing about staleness
        return None
    if it is not None and int(it) != last:
        return f"{display(log)} ends at iteration {last}, {display(checkpoint)} at {it}"
    return None


def read_progress_iterations(log: Path) -> np.ndarray:
    from stagrl.reports.plots import read_progress

    return read_progress(log)["iteration"]


def figure1(out: Path, ckpt: Path, ckpt_dir: Path, notices: list[str]) -> dict[str, Any]:
    """Figure 1: smoothed episodic training return of MADDPG, MAPPO and STA-GRL."""
    from stagrl.reports.plots import return_curves

    logs: dict[str, Path] = {}
    missing: dict[str, str] = {}
    horizon = ScenarioConfig().horizon
    for algo, label in FIG1_ALGOS:
        cands = [ckpt] if algo == "stagrl" else []
        if algo in POLICIES and POLICIES[algo].learned:
            try:
                path = getattr(make_policy(algo, ScenarioConfig()), "checkpoint", None)
                if path is not None:
                    cands.append(Path(path))
            except ValueError:
                pass
        cands.append(ckpt_dir / f"{algo}-n{TABLE4_AGENTS}-l{TABLE4_RATE:g}.pt")
        found = next(((c, lg) for c in cands if (lg := training_log(c)) is not None), None)
        if found is None:
            missing[label] = f"no training log ({display(cands[-1].with_suffix('.progress.csv'))})"
            notices.append(f"fig1 {label}: {missing[label]}")
            continue
        cand, logs[label] = found
        stale = _log_mismatch(cand, logs[label])
        if stale:
            notices.append(f"fig1 {label}: {stale}")
    png = return_curves(logs, out / "fig1.png", horizon=horizon, missing=missing)
    return {
        "png": display(png),
        "logs": {k: {"path": display(v), "sha256": sha256_file(v)} for k, v in logs.items()},
        "missing": missing,
        "seeds": figure1_seeds(out, ckpt_dir, notices),
    }


def figure1_seeds(out: Path, ckpt_dir: Path, notices: list[str]) -> dict[str, Any]:
    """``fig1-seeds.png``: the held-out TCR logged during training (``eval/tcr``, 32
    episodes from the group's first seed) of each group of :data:`FIG1_SEED_GROUPS`, mean
    and band over the training seeds whose logs are in ``ckpt_dir``; a reference line per
    set of episodes drawn (:data:`FIG1_REFERENCE` on the same episodes)."""
    from stagrl.reports.plots import seed_bands

    groups: dict[str, list[Path]] = {}
    missing: dict[str, str] = {}
    for label, stem, _ in FIG1_SEED_GROUPS:
        stems = [seed_stem(stem, s) for s in FIG1_SEEDS]
        found = [p for x in stems if (p := ckpt_dir / f"{x}.progress.csv").is_file()]
        if found:
            groups[label] = found
        else:
            missing[label] = f"no training log ({display(ckpt_dir / f'{stem}.progress.csv')})"
            notices.append(f"fig1-seeds {label}: {missing[label]}")
    cfg = ScenarioConfig(num_agents=TABLE4_AGENTS, arrival_rate=TABLE4_RATE)
    references = {}
    # one line per set of episodes the drawn groups' logs evaluate
    for first in dict.fromkeys(f for label, _, f in FIG1_SEED_GROUPS if label in groups):
        which = "test" if first == EVAL_SEED else "validation"
        tcr = run_episodes(FIG1_REFERENCE, cfg, FIG1_EVAL_EPISODES, first, progress=False)["tcr"]
        label = f"{FIG1_REFERENCE}, the same {FIG1_EVAL_EPISODES} {which} episodes"
        references[label] = float(np.nanmean(tcr))
    png = seed_bands(groups, out / "fig1-seeds.png", references=references)
    return {
        "png": display(png),
        "logs": {k: [{"path": display(p), "sha256": sha256_file(p)} for p in v]
                 for k, v in groups.items()},
        "missing": missing,
        "references": references,
    }  # fmt: skip


# ---------------------------------------------------------------------- Figure 2
def attention_trace(
    checkpoint: str | Path | None = None,
    seed: int = EVAL_SEED,
    config: ScenarioConfig | None = None,
    window: int = FIG2_WINDOW,
) -> dict[str, Any]:
    """Run one real episode with the STGGA actor (argmax actions) and pick the agent,
    window and three tasks that best show Figure 2's story: long co-observation, an expiry
    and a change of target. Tasks are labelled A, B, C by deadline (A most urgent)."""
    cfg = config or ScenarioConfig(num_agents=FIG2_AGENTS, arrival_rate=FIG2_RATE)
    ep = _record_episode(make_policy("stagrl", cfg, checkpoint=checkpoint).actor, cfg, seed)
    att, pos, target, status = ep["att"], ep["pos"], ep["target"], ep["status"]
    start, end, deadline, task_pos = ep["start"], ep["end"], ep["deadline"], ep["task_pos"]
    dt = cfg.dt
    w = min(window, cfg.horizon)
    best = _pick_window(att, target, status, end, w, dt)
    if best is None:
        raise ValueError(f"no agent observed three tasks for 5 steps in episode {seed}")
    measure = attention_measure(att, pos, task_pos, deadline, dt)
    _score, s0, agent, tasks = best
    tasks.sort(key=lambda j: deadline[j])
    labels = ["Task A", "Task B", "Task C"]
    sl = slice(s0, s0 + w)
    dist = np.linalg.norm(pos[sl, agent, None, :] - task_pos[None, tasks, :], axis=-1)  # [W, 3]
    a = att[sl, agent][:, tasks].T  # [3, W]
    d = np.where(np.isfinite(a), dist.T, np.nan)
    expiry, service = {}, {}
    for lab, j in zip(labels, tasks, strict=True):
        step_end = int(round(end[j] / dt)) if math.isfinite(end[j]) else None
        inside = step_end is not None and s0 <= step_end <= s0 + w
        expiry[lab] = step_end if inside and status[j] == EXPIRED else None
        step_start = int(round(start[j] / dt)) if math.isfinite(start[j]) else None
        inside = step_start is not None and s0 <= step_start <= s0 + w
        service[lab] = step_start if inside else None  # an agent reached it
    switches = []
    prev = target[s0 - 1, agent] if s0 > 0 else -1
    for t in range(s0, s0 + w):
        cur = target[t, agent]
        if cur >= 0 and cur != prev:
            switches.append((t, labels[tasks.index(cur)] if cur in tasks else "other"))
        prev = cur
    return {
        "seed": seed,
        "agent": agent,
        "window": [s0, s0 + w - 1],
        "task_ids": tasks,
        "labels": labels,
        "deadline_s": [float(deadline[j]) for j in tasks],
        "step": np.arange(s0, s0 + w),
        "attention": a,
        "distance": d,
        "target": target[sl, agent],
        "expiry_steps": expiry,
        "service_steps": service,
        "switches": switches,
        "observed": np.isfinite(att[sl, agent]).sum(-1),  # [W] tasks the agent observes
        "measure": measure,
    }


def _record_episode(actor: Any, cfg: ScenarioConfig, seed: int) -> dict[str, np.ndarray]:
    """One episode of ``actor`` (argmax actions): per step each agent's head-mean attention
    to every task slot ``att`` [T, N, M] (NaN = not observed), its position ``pos``
    [T, N, 2] and its target after the step's decision ``target`` [T, N]; then the tasks'
    ``status``, ``start``, ``end``, ``deadline`` [M] and ``task_pos`` [M, 2]."""
    env = SwarmEnv(cfg, num_envs=1)
    obs = env.reset(seeds=[seed])
    n, m = cfg.num_agents, env.num_task_slots
    steps = cfg.horizon
    att = np.full((steps, n, m), np.nan)  # [T, N, M] head-mean alpha, NaN = not observed
    pos = np.zeros((steps, n, 2))
    target = np.full((steps, n), -1)  # target after the step's decision
    state = actor.initial_state(1, n)
    with torch.inference_mode():
        for t in range(steps):
            logits, state, extras = actor(obs, state)
            alpha = extras["attention"].mean(2)[0]  # [N, K]
            ids = obs["task_id"][0]  # [N, K]
            ai, ki = torch.nonzero(ids >= 0, as_tuple=True)
            att[t, ai.numpy(), ids[ai, ki].numpy()] = alpha[ai, ki].double().numpy()
            pos[t] = env.pos[0].double().numpy()
            obs, _r, done, _info = env.step(logits.argmax(-1))
            target[t] = obs["target"][0].numpy()
            if bool(done.all()):
                break
    return {
        "att": att,
        "pos": pos,
        "target": target,
        "status": env.status[0].numpy(),
        "end": env.end_time[0].double().numpy(),
        "start": env.start_time[0].double().numpy(),
        "deadline": env.tasks.deadline[0].double().numpy(),
        "task_pos": env.tasks.pos[0].double().numpy(),
    }


def _pick_window(
    att: np.ndarray, target: np.ndarray, status: np.ndarray, end: np.ndarray, w: int, dt: float
) -> tuple[float, int, int, list[int]] | None:
    """Figure 2's ``(score, first step, agent, three task ids)``: the window of ``w`` steps
    (starting every 5 steps) and agent whose three most observed tasks score highest:
    steps observed, + 40 for an expiry in the window, + 40 for a target among them; None
    when no agent observes three tasks for 5 steps of a window."""
    steps, n, m = att.shape
    seen = np.isfinite(att)  # [T, N, M]
    cum = np.concatenate([np.zeros((1, n, m)), seen.cumsum(0)])  # [T+1, N, M]
    best = None
    for s0 in range(0, steps - w + 1, 5):
        counts = cum[s0 + w] - cum[s0]  # [N, M]
        for i in range(n):
            top = np.argsort(-counts[i], kind="stable")[:3]
            if counts[i, top[-1]] < 5:
                continue
            score = float(counts[i, top].sum())
            in_win = [(s0 * dt < end[j] <= (s0 + w) * dt) for j in top]
            if any(status[j] == EXPIRED and in_win[k] for k, j in enumerate(top)):
                score += 40
            tgt = target[s0 : s0 + w, i]
            if any((tgt == j).any() for j in top):
                score += 40
            if best is None or score > best[0]:
                best = (score, s0, i, [int(j) for j in top])
    return best


def attention_measure(
    att: np.ndarray, pos: np.ndarray, task_pos: np.ndarray, deadline: np.ndarray, dt: float
) -> dict[str, float]:
    """Does attention tell the observed tasks apart? Over every agent-step with at least
    two observed tasks (``att`` [T, N, M], NaN = not observed): how often (%) the
    most-attended task is the most urgent one (least time to deadline) and the nearest
    one, what uniform attention would give (the mean of 1/K), and the mean spread
    max - min alpha beside the mean 1/K."""
    urgent = nearest = chance = spread = 0.0
    count = 0
    for t in range(att.shape[0]):
        for i in range(att.shape[1]):
            js = np.flatnonzero(np.isfinite(att[t, i]))
            if len(js) < 2:
                continue
            alpha = att[t, i, js]
            top = js[int(np.argmax(alpha))]
            urgent += float(top == js[int(np.argmin(deadline[js] - t * dt))])
            dist = np.linalg.norm(task_pos[js] - pos[t, i], axis=-1)
            nearest += float(top == js[int(np.argmin(dist))])
            chance += 1.0 / len(js)
            spread += float(alpha.max() - alpha.min())
            count += 1
    if count == 0:
        return {"agent_steps": 0}
    return {
        "agent_steps": count,
        "top_is_most_urgent": 100.0 * urgent / count,
        "top_is_nearest": 100.0 * nearest / count,
        "uniform": 100.0 * chance / count,
        "spread": spread / count,
        "mean_inverse_k": chance / count,
    }


def figure2(out: Path, ckpt: Path, seed: int) -> dict[str, Any]:
    """Figure 2: attention of one agent to three tasks over an execution window."""
    from stagrl.reports.plots import attention_figure

    trace = attention_trace(ckpt, seed)
    title = (
        f"Figure 2: agent {trace['agent']}, episode {seed} (N = {FIG2_AGENTS}, "
        f"λ = {FIG2_RATE:g}), steps {trace['window'][0]}-{trace['window'][1]}"
    )
    png = attention_figure(trace, out / "fig2.png", title=title)
    head = ["step"] + [f"attention_{lab[-1]}" for lab in trace["labels"]]
    head += [f"distance_{lab[-1]}" for lab in trace["labels"]] + ["target_task_id"]
    body = []
    for k, s in enumerate(trace["step"]):
        body.append(
            [int(s)]
            + [num(trace["attention"][r, k]) for r in range(3)]
            + [num(trace["distance"][r, k]) for r in range(3)]
            + [int(trace["target"][k])]
        )
    write_csv(out / "fig2.csv", head, body)
    keep = (
        "seed",
        "agent",
        "window",
        "task_ids",
        "labels",
        "deadline_s",
        "expiry_steps",
        "service_steps",
        "switches",
        "measure",
    )
    return {
        "png": display(png),
        "csv": display(out / "fig2.csv"),
        **{k: _jsonable(trace[k]) for k in keep},
    }

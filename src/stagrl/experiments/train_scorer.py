"""Train ``stagrl-auction``'s edge scorer by DAgger on a centralised teacher (ours).

One iteration: E whole episodes played by the learner itself (``stagrl-auction`` on the
live scorer: its own auction decides what happens, so the labels are on the states the
learner visits; at the start the scorer's residual is 0, so the learner is auction-cover),
the teacher (``PPOConfig.bc_teacher``, default ``match-cover``: a centralised matching
that reads the global state) labelling each step, then ``epochs`` passes of the row and
column cross-entropies (:mod:`stagrl.algorithms.scorer_bc`). The learner never sees the
teacher's inputs: only its labels enter the loss.

What is stored: every ``STORE_EVERY``-th step, each agent that bids (its observation, its
scorer state before the step, auction-cover's bids and the teacher's task id). The PPO
fine-tuning phase is not implemented: a run has at most ``bc_iterations`` iterations,
all imitation.
The run loop, checkpoints and resume are :func:`stagrl.experiments.run_loop.run`'s.
"""

from __future__ import annotations

from typing import Any

import torch

from stagrl.algorithms.ppo import PPOConfig
from stagrl.algorithms.scorer_bc import ScorerData, scorer_bc_update
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.train import make_ppo_learner
from stagrl.policies.auction_learned import LearnedAuctionPolicy
from stagrl.policies.base import Policy

STORE_EVERY = 2  # steps between stored groups (neighbouring steps are near duplicates)
DEFAULT_TEACHER = "match-cover"
# the scorer's inputs kept per row (the actor's local keys; action_mask and free are its own)
SCORER_KEYS = (
    "agent", "tasks", "edges", "claims", "relayed", "task_mask", "task_id", "time_left",
    "in_service",
)  # fmt: skip


def scorer_teacher(name: str, scenario: ScenarioConfig) -> Policy:
    """The teacher ``name`` (any fixed allocator; centralised ones read the global state)."""
    from stagrl.policies import make_policy

    teacher = make_policy(name or DEFAULT_TEACHER, scenario)
    if teacher.learned or teacher.offline:
        raise ValueError(f"bc_teacher {name!r} must be an online, fixed allocator (match-cover)")
    return teacher


def teacher_labels(teacher: Policy, obs: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[E, N]`` the task id the teacher gives each agent this step (-1 none): a free
    agent's matched task, an agent in service's reservation (``reserved``, the matching's);
    a local teacher's chosen slot."""
    out = teacher.act(obs)
    actions = out[0] if isinstance(out, tuple) else out  # [E, N]
    if teacher.mode == "global":
        gid = obs["global_task_id"]  # [E, A]
        col = actions.clone()
        reserved = getattr(teacher, "reserved", None)
        if reserved is not None:
            reserved = torch.as_tensor(reserved, dtype=torch.long)
            col = torch.where(obs["in_service"] & (reserved >= 0), reserved, col)
        ok = col >= 0
        picked = gid.gather(1, col.clamp(min=0)) if gid.shape[1] else torch.zeros_like(col)
        return torch.where(ok, picked, -1)
    ids = obs["task_id"]  # [E, N, K]
    slot = (actions - 1).clamp(min=0).unsqueeze(-1)
    picked = ids.gather(2, slot).squeeze(-1) if ids.shape[-1] else torch.zeros_like(actions)
    return torch.where(actions > 0, picked, -1)


def _pad_cat(parts: list[torch.Tensor], fill: float | int | bool) -> torch.Tensor:
    """Concatenate along dim 0, padding the other dims to the largest."""
    shape = [max(p.shape[d] for p in parts) for d in range(1, parts[0].dim())]
    total = sum(p.shape[0] for p in parts)
    out = parts[0].new_full((total, *shape), fill)
    start = 0
    for p in parts:
        out[(slice(start, start + p.shape[0]), *(slice(0, s) for s in p.shape[1:]))] = p
        start += p.shape[0]
    return out


def _fill(t: torch.Tensor) -> float | int | bool:
    if t.dtype == torch.bool:
        return False
    return -1 if not t.dtype.is_floating_point else 0.0


def collect_labels(
    env: SwarmEnv, policy: LearnedAuctionPolicy, teacher: Policy, seeds: list[int]
) -> tuple[ScorerData, dict[str, torch.Tensor], dict[str, float]]:
    """Play one batch of episodes with ``policy``, labelled by ``teacher``. Returns the
    stored rows, ``info["episode"]`` and rollout diagnostics (``bc/executed_agreement``:
    labelled agents whose auction result is the teacher's task; ``bc/departures``: the
    share of choices that differ from auction-cover's; ``bc/residual_rms_s``: the root mean
    square of the learned residual over the bids, in seconds)."""
    obs = env.reset(seeds=seeds)
    e, n = obs["agent"].shape[:2]
    policy.reset(e, seeds)
    teacher.reset(e, seeds)
    policy.choices = policy.departures = 0
    rows: dict[str, list[torch.Tensor]] = {}
    group_of, agent_of, base_of, label_of, ready_of = [], [], [], [], []
    groups = labelled = agreed = bids = 0
    residual_sq = 0.0
    info: dict[str, Any] = {}
    for t in range(env.cfg.horizon):
        out = policy.act(obs)
        labels = teacher_labels(teacher, obs)  # [E, N]
        base = policy.base_bids  # [E, N, K]
        ids = obs["task_id"]
        biddable = torch.isfinite(base) & (ids == labels.unsqueeze(-1)) & (labels >= 0)[..., None]
        labels = torch.where(biddable.any(-1), labels, -1)
        has = labels >= 0
        labelled += int(has.sum())
        agreed += int((has & (policy.held == labels)).sum())
        live = torch.isfinite(base)
        residual_sq += float((policy.residual[live] ** 2).sum())
        bids += int(live.sum())
        bidding = torch.isfinite(base).any(-1)  # [E, N]
        if t % STORE_EVERY == 0 and bool(has.any()):
            keep_env = has.any(1)  # [E] groups with a label
            sel = bidding & keep_env.unsqueeze(1)  # [E, N]
            env_idx, agent_idx = sel.nonzero(as_tuple=True)
            local_group = torch.cumsum(keep_env.long(), 0) - 1  # [E]
            group_of.append(groups + local_group[env_idx])
            groups += int(keep_env.sum())
            agent_of.append(agent_idx)
            base_of.append(base[env_idx, agent_idx])
            label_of.append(labels[env_idx, agent_idx])
            ready_of.append(policy.ready[env_idx, agent_idx])
            for key in SCORER_KEYS:
                if key in obs:
                    rows.setdefault(key, []).append(obs[key][env_idx, agent_idx])
            for key, v in policy.stored_state(env_idx, agent_idx).items():
                rows.setdefault("state." + key, []).append(v)
        step = env.step(*out) if isinstance(out, tuple) else env.step(out)
        obs, _reward, done, info = step
        if bool(done.all()):
            break
    if "episode" not in info:
        raise RuntimeError("the rollout ended before the episodes did (no info['episode'])")
    if not groups:
        raise ValueError("the teacher labelled no agent in this rollout: nothing to imitate")
    cat = {key: _pad_cat(v, _fill(v[0])) for key, v in rows.items()}
    base = _pad_cat(base_of, -torch.inf)
    data = ScorerData(
        group=torch.cat(group_of),
        agent=torch.cat(agent_of),
        obs={k: v for k, v in cat.items() if not k.startswith("state.")},
        state={k[6:]: v for k, v in cat.items() if k.startswith("state.")},
        base=base.masked_fill(~cat["task_mask"][:, : base.shape[1]], -torch.inf),
        labels=torch.cat(label_of),
        ready=torch.cat(ready_of),
        num_groups=groups,
        num_agents=n,
    )
    diag = {
        "bc/executed_agreement": agreed / max(labelled, 1),
        "bc/departures": policy.departures / max(policy.choices, 1),
        "bc/rows": float(data.num_rows),
        "bc/residual_rms_s": (residual_sq / max(bids, 1)) ** 0.5,
    }
    return data, info["episode"], diag


class ScorerTrainer:
    """DAgger for ``stagrl-auction`` in :func:`~stagrl.experiments.run_loop.run` (module
    docstring); its settings are PPOConfig's (``num_envs``, ``lr``, ``epochs``,
    ``num_minibatches``, ``max_grad_norm``, ``bc_teacher``)."""

    trainer = "scorer"
    config = ("PPO config", "ppo", PPOConfig)

    def make_learner(self, spec, scenario, cfg, actor_config, critic_config, seed, out, saved):
        # the critic is kept for a PPO phase
        learner = make_ppo_learner(spec, scenario, cfg, actor_config, critic_config, seed)
        self.cfg = cfg
        self.teacher = scorer_teacher(cfg.bc_teacher, scenario)  # a bad name fails first
        if saved is not None:
            learner.load_state_dict(saved)
        return learner

    def collect(self, env, learner, seeds, env_steps):
        if env_steps // (env.cfg.horizon * env.num_envs) >= self.cfg.bc_iterations:
            raise ValueError(
                f"stagrl-auction trains by imitation only: more iterations than "
                f"bc_iterations={self.cfg.bc_iterations} need the PPO phase, not implemented"
            )
        policy = LearnedAuctionPolicy(env.cfg, scorer=learner.actor, compare=True)
        teacher = scorer_teacher(self.cfg.bc_teacher, env.cfg)
        learner.actor.eval()
        return collect_labels(env, policy, teacher, seeds)

    def update(self, data, learner):
        cfg = self.cfg
        return scorer_bc_update(data, learner.actor, learner.actor_optim, learner.generator, cfg)

    def after_eval(self, learner) -> None:
        pass

    def after_save(self, snapshot, out, complete) -> None:
        pass

    def memory(self, scenario, cfg, actor_config, critic_config) -> dict[str, int]:
        # stored rows: every STORE_EVERY-th step, every agent, ~16 slots of the gate state
        rows = cfg.num_envs * scenario.num_agents * scenario.horizon // STORE_EVERY
        return {"--num-envs": rows * 16 * (actor_config.hidden + 16) * 4}

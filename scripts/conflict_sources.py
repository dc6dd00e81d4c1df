"""Where a local allocator's conflicts come from: a markdown table of per-decision
diagnostics on stdout.

    python scripts/conflict_sources.py --episodes 32 --policy least-slack \\
        --policy stagrl-relay --policy stagrl-relay=runs/my-run/checkpoint.pt

Runs each allocator on the same held-out episodes (seeds 1,000,000 ...) in one batch and
prints, per allocator:

- ``tcr``, ``acr`` (%), ``completed/arrived`` (%), as `stagrl evaluate`;
- of the free agents' commitments (action k >= 1): the % to a relayed slot, the % to a
  task a heard agent is already flying to (``claimed``; with ``lead < 0``, i.e. the
  claimant is farther: a *take*), and the % where a heard free agent is nearer
  (``nearer_free``);
- of the travelling agent-steps in conflict (the ACR numerator), the % whose co-claimants
  are all within ``comm_radius`` (heard) and the % with at least one unheard;
- how conflicts begin: the % of commitments that make one (``onsets``: the agent's new
  target is one another travelling agent has after the step), and of those the % where
  every co-claimant committed in the same step (``simultaneous``), the % to a relayed slot
  (``onset_relayed``) and the % where a co-claimant was beyond ``comm_radius`` when the
  agent committed (``onset_unheard``).

A committed agent keeps its task (eq. 3), so a take of a claimed task leaves two agents
flying to it until one starts service: that is the conflict ``least-slack-yield`` avoids.
``--set KEY=VALUE`` overrides any other ScenarioConfig field (e.g. ``horizon=50``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import torch
from _common import UsageError, add_scenario, parser, run, scenario

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.policies import make_policy


def diagnose(name: str, cfg: ScenarioConfig, episodes: int) -> dict[str, float]:
    """``name``: a registered policy, or ``NAME=CHECKPOINT`` for a learned one."""
    name, _, checkpoint = name.partition("=")
    policy = make_policy(name, cfg, **({"checkpoint": checkpoint} if checkpoint else {}))
    env_cfg = policy.env_config(cfg)
    env = SwarmEnv(env_cfg, num_envs=episodes)
    seeds = [1_000_000 + i for i in range(episodes)]
    obs = env.reset(seeds=seeds)
    policy.reset(episodes, seeds)
    n = cfg.num_agents
    eye = torch.eye(n, dtype=torch.bool)
    count = dict.fromkeys(("commits", "relayed", "claimed", "take", "nearer_free"), 0)
    count.update(travel=0, conflict=0, heard=0)
    count.update(onsets=0, simultaneous=0, onset_relayed=0, onset_unheard=0)
    with torch.inference_mode():
        for _ in range(cfg.horizon):
            action = policy.act(obs)
            commit = obs["free"] & (action >= 1)
            slot = (action - 1).clamp(min=0).unsqueeze(-1)  # [E, N, 1]
            if obs["claims"].shape[2]:
                claims = obs["claims"].gather(2, slot.unsqueeze(-1).expand(-1, -1, 1, 3))[:, :, 0]
                relayed = obs["relayed"].gather(2, slot).squeeze(-1)
            else:  # no task slot anywhere this step: nobody can commit
                claims = obs["claims"].new_zeros(*commit.shape, 3)
                relayed = torch.zeros_like(commit)
            claimed = claims[..., 0] > 0
            count["commits"] += int(commit.sum())
            count["relayed"] += int((commit & relayed).sum())
            count["claimed"] += int((commit & claimed).sum())
            count["take"] += int((commit & claimed & (claims[..., 1] <= 0)).sum())
            count["nearer_free"] += int((commit & (claims[..., 2] > 0)).sum())
            far_before = torch.cdist(env.pos, env.pos) > env_cfg.comm_radius
            obs, _, done, info = env.step(action)
            travel = (env.target >= 0) & ~env.in_service  # [E, N]
            target = torch.where(travel, env.target, -1 - torch.arange(n))  # unique if not
            shared = (target.unsqueeze(-1) == target.unsqueeze(-2)) & ~eye  # [E, N, N]
            conflict = shared.any(-1) & travel
            far = torch.cdist(env.pos, env.pos) > env_cfg.comm_radius
            new = commit & travel  # [E, N] committed this step, now flying to the task
            onset = new & shared.any(-1)
            count["onsets"] += int(onset.sum())
            older = shared & ~new.unsqueeze(-2)  # co-claimants that committed before
            count["simultaneous"] += int((onset & ~older.any(-1)).sum())
            count["onset_relayed"] += int((onset & relayed).sum())
            count["onset_unheard"] += int((onset & (shared & far_before).any(-1)).sum())
            count["travel"] += int(travel.sum())
            count["conflict"] += int(conflict.sum())
            count["heard"] += int((conflict & ~(shared & far).any(-1)).sum())
            if bool(done.all()):
                break
    ep = info["episode"]
    out = {key: float(ep[key].double().nanmean()) for key in ("tcr", "acr", "completion_rate")}
    commits = max(count["commits"], 1)
    for key in ("relayed", "claimed", "take", "nearer_free"):
        out[key] = 100.0 * count[key] / commits
    out["conflict_heard"] = 100.0 * count["heard"] / max(count["conflict"], 1)
    out["conflict_unheard"] = 100.0 - out["conflict_heard"] if count["conflict"] else 0.0
    out["onsets"] = 100.0 * count["onsets"] / commits
    for key in ("simultaneous", "onset_relayed", "onset_unheard"):
        out[key] = 100.0 * count[key] / max(count["onsets"], 1)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    p = parser(__file__, __doc__)
    p.add_argument("--policy", action="append", required=True)
    p.add_argument("--episodes", type=int, default=32)
    add_scenario(p)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = scenario(args)
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    cols = ("tcr", "acr", "completion_rate", "relayed", "claimed", "take", "nearer_free")
    cols += ("conflict_heard", "conflict_unheard", "onsets", "simultaneous", "onset_relayed")
    cols += ("onset_unheard",)
    print("| policy | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for name in args.policy:
        row = diagnose(name, cfg, args.episodes)
        print(f"| {name} | " + " | ".join(f"{row[c]:.1f}" for c in cols) + " |", flush=True)


if __name__ == "__main__":
    sys.exit(run(main))

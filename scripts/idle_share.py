"""How often a learned MLP allocator stays idle when it could commit: one line per
checkpoint and action mode on stdout.

    python scripts/idle_share.py --episodes 20 checkpoints/maddpg-n30-l0.6.pt

For each checkpoint (MADDPG or MAPPO; the scenario, relay options included, comes from
the checkpoint) runs the same held-out episodes (seeds 1,000,000 ...) in one batch, once
with argmax actions and once sampled, and prints: the agent-steps where a free agent has
at least one legal task (its decisions; an agent that stays idle is asked again the next
step), the % of those where it chose action 0 (stay idle), the % of all agent-steps spent
so (idle with a legal task in view), and the episodes' mean TCR.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import torch
from _common import UsageError, parser, run

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.experiments.evaluate import EVAL_SEED
from stagrl.policies import make_policy
from stagrl.policies.learned import read_checkpoint


def idle_share(
    checkpoint: str, episodes: int, deterministic: bool
) -> tuple[int, float, float, float]:
    ckpt = read_checkpoint(checkpoint)  # one-line ValueError when missing or not one
    cfg = ScenarioConfig(**ckpt["scenario"])
    env = SwarmEnv(cfg, num_envs=episodes, seed=EVAL_SEED)
    policy = make_policy(ckpt["algo"], cfg, checkpoint=checkpoint, deterministic=deterministic)
    decisions = idle = 0
    with torch.inference_mode():
        obs = env.reset(seed=EVAL_SEED)
        policy.reset(episodes)
        for _ in range(cfg.horizon):
            act = policy.act(obs)
            can = obs["free"] & obs["action_mask"][..., 1:].any(-1)  # [E, N]
            decisions += int(can.sum())
            idle += int((can & (act == 0)).sum())
            obs, _reward, _done, info = env.step(act)
    agent_steps = episodes * cfg.num_agents * cfg.horizon
    tcr = float(info["episode"]["tcr"].mean())
    return decisions, 100.0 * idle / max(decisions, 1), 100.0 * idle / agent_steps, tcr


def main(argv: Sequence[str] | None = None) -> None:
    ap = parser(__file__, __doc__)
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    for path in args.checkpoints:
        for det in (True, False):
            n, share, steps, tcr = idle_share(path, args.episodes, det)
            mode = "argmax" if det else "sampled"
            print(
                f"{path} {mode}: {n} decisions, {share:.1f} % idle; idle with a legal task "
                f"in {steps:.1f} % of agent-steps; TCR {tcr:.1f} %"
            )


if __name__ == "__main__":
    sys.exit(run(main))

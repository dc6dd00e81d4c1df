"""Where a trained STA-GRL actor departs from a fixed rule, on its own trajectory: counts
of the ways they differ, on stdout.

    python scripts/departures.py checkpoints/stagrl-finish-n30-l0.6.pt \\
        --rule least-slack-finish

Runs the checkpoint's argmax actor on held-out episodes (validation seeds 2,000,000 ...
by default; the scenario, relay options included, comes from the checkpoint) and, at
every step, asks the rule for its action on the same observation. Over the agent-steps
where a free agent has at least one slot in view (its choices), it counts where the two
differ and how: the actor stays idle where the rule takes a task; the rule stays idle
where the actor takes one; both take a task but not the same one, and then whether the
actor's task is the nearer, whether either is a relayed one, whether the actor's has more
slack, and whether only the rule's would finish before the horizon. Prints the counts and
the actor's TCR and completed/arrived on these episodes.
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Sequence

import torch
from _common import UsageError, parser, run

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.env.rules import Kinematics, finishes_in_time, slack_seconds
from stagrl.experiments.evaluate import VALID_SEED
from stagrl.policies import make_policy
from stagrl.policies.learned import read_checkpoint


def at_action(x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``[E, N]`` per-slot ``x [E, N, K]`` at each agent's action (slot 0's for idle)."""
    return x.gather(-1, (action - 1).clamp(min=0).unsqueeze(-1)).squeeze(-1)


def departures(checkpoint: str, rule: str, episodes: int, seed: int) -> tuple[Counter, dict]:
    scenario = ScenarioConfig(**read_checkpoint(checkpoint)["scenario"])
    actor = make_policy("stagrl", scenario, checkpoint=checkpoint)
    teacher = make_policy(rule, scenario)
    cfg = actor.env_config(scenario)
    if teacher.env_config(scenario) != cfg:
        raise UsageError(f"{rule} does not read the observation of {checkpoint}")
    env = SwarmEnv(cfg, num_envs=episodes, seed=0)
    obs = env.reset(seeds=list(range(seed, seed + episodes)))
    actor.reset(episodes)
    teacher.reset(episodes)
    kin = Kinematics.of(cfg)
    count: Counter = Counter()
    info: dict = {}
    for _ in range(cfg.horizon):
        a, r = actor.act(obs), teacher.act(obs)
        if obs["task_mask"].shape[-1] == 0:  # no task slot anywhere this step: no choice
            obs, _, done, info = env.step(a)
            continue
        choice = obs["free"] & obs["task_mask"].any(-1)
        differ = choice & (a != r)
        both = differ & (a > 0) & (r > 0)
        dist = obs["edges"][..., 2]
        count["choices"] += int(choice.sum())
        count["differ"] += int(differ.sum())
        count["actor idle, rule takes a task"] += int((differ & (a == 0)).sum())
        count["rule idle, actor takes a task"] += int((differ & (r == 0)).sum())
        count["both take a task, not the same"] += int(both.sum())
        nearer = at_action(dist, a) < at_action(dist, r)
        count["... the actor's is nearer"] += int((both & nearer).sum())
        count["... the rule's is relayed"] += int((both & at_action(obs["relayed"], r)).sum())
        count["... the actor's is relayed"] += int((both & at_action(obs["relayed"], a)).sum())
        slack = slack_seconds(obs["tasks"], obs["edges"], kin)
        count["... the actor's has more slack"] += int(
            (both & (at_action(slack, a) > at_action(slack, r))).sum()
        )
        fin = finishes_in_time(obs["tasks"], obs["edges"], obs["time_left"], kin)
        late = both & at_action(fin, r) & ~at_action(fin, a)
        count["... only the rule's finishes in time"] += int(late.sum())
        obs, _, done, info = env.step(a)
        if bool(done.all()):
            break
    ep = info["episode"]
    rates = {k: float(ep[k].float().nanmean()) for k in ("tcr", "completion_rate")}
    return count, rates


def main(argv: Sequence[str] | None = None) -> None:
    p = parser(__file__, __doc__)
    p.add_argument("checkpoint")
    p.add_argument("--rule", default="least-cost-reach")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seed", type=int, default=VALID_SEED)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    count, rates = departures(args.checkpoint, args.rule, args.episodes, args.seed)
    choices = max(count["choices"], 1)
    print(f"{args.checkpoint} against {args.rule}, {args.episodes} episodes, seed {args.seed:,}")
    for key, value in count.items():
        share = f"{100 * value / choices:5.1f} % of choices" if key != "choices" else ""
        print(f"  {key:34s} {value:7d}  {share}")
    print(f"  actor: TCR {rates['tcr']:.1f}, completed/arrived {rates['completion_rate']:.1f}")


if __name__ == "__main__":
    sys.exit(run(main))

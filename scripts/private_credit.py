"""What one agent's own reward pays it for serving a task, under the `team` preset: the
break-even distances and the share of commitments beyond them, on stdout.

    python scripts/private_credit.py --episodes 20 --rule least-slack-yield

Under ``reward = "team"`` every start of the env pays each agent ``w_comp / N`` and every
expiry costs each agent ``w_exp / N``, while the distance term ``w_dist * flown`` stays the
agent's own. A learner that maximises each agent's own return (MADDPG's per-agent
``Q_i``) therefore sees a commitment to a task at distance ``d`` as worth at most
``w_comp / N + w_exp / N - w_dist * d`` to the committing agent (the start it makes, and
the expiry it saves if the task would otherwise expire), against ``w_comp - w_dist * d``
(plus ``w_exp`` saved) to the team. This script runs a fixed rule on the relay inputs of
``stagrl-relay`` (seeds 1,000,000 ...), records the distance from each agent to its task
at every commitment (a free agent taking a target), and prints the break-even distances
and the share of the rule's commitments beyond them, i.e. the commitments that the
committing agent's own return pays less for than they cost it. ``--set KEY=VALUE``
overrides a ScenarioConfig field (e.g. ``horizon=50``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import torch
from _common import UsageError, add_scenario, parser, run, scenario

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.experiments.evaluate import EVAL_SEED
from stagrl.policies import make_policy

RELAY = {"reward": "team", "w_exp": 3.0, "relay_hops": 1, "relay_claims": True}


def commitment_distances(
    rule: str, episodes: int, cfg: ScenarioConfig
) -> tuple[ScenarioConfig, torch.Tensor, float]:
    """The scenario, the agent-to-task distance (m) of every commitment, and the mean TCR."""
    env = SwarmEnv(cfg, num_envs=episodes, seed=EVAL_SEED)
    policy = make_policy(rule, cfg)
    dists = []
    with torch.inference_mode():
        obs = env.reset(seed=EVAL_SEED)
        policy.reset(episodes)
        for _ in range(cfg.horizon):
            free = env.target < 0
            pos = env.pos.clone()
            obs, _reward, _done, info = env.step(policy.act(obs))
            took = free & (env.target >= 0)  # [E, N] committed this step
            e_idx, a_idx = took.nonzero(as_tuple=True)
            task = env.tasks.pos[e_idx, env.target[e_idx, a_idx]]  # [C, 2]
            dists.append(torch.linalg.vector_norm(task - pos[e_idx, a_idx], dim=-1))
    return cfg, torch.cat(dists), float(info["episode"]["tcr"].mean())


def main(argv: Sequence[str] | None = None) -> None:
    ap = parser(__file__, __doc__)
    ap.add_argument("--rule", default="least-slack-yield")
    ap.add_argument("--episodes", type=int, default=20)
    add_scenario(ap, agents=False)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    base = scenario(args, num_agents=30, arrival_rate=0.6, **RELAY)
    cfg, d, tcr = commitment_distances(args.rule, args.episodes, base)
    if d.numel() == 0:
        raise UsageError(f"{args.rule} made no commitment in {args.episodes} episodes")
    n = cfg.num_agents
    start_only = cfg.w_comp / (n * cfg.w_dist)
    with_expiry = (cfg.w_comp + cfg.w_exp) / (n * cfg.w_dist)
    team = cfg.w_comp / cfg.w_dist
    print(f"{args.rule}: {d.numel()} commitments in {args.episodes} episodes, TCR {tcr:.1f} %")
    print(f"distance at commitment (m): median {float(d.median()):.0f}, "
          f"mean {float(d.mean()):.0f}, 90th percentile {float(d.quantile(0.9)):.0f}")  # fmt: skip
    for name, bound in (
        ("the committing agent, the start only (w_comp/N)", start_only),
        ("the committing agent, the start and a saved expiry ((w_comp+w_exp)/N)", with_expiry),
        ("the team, the start only (w_comp)", team),
    ):
        share = 100.0 * float((d > bound).float().mean())
        print(f"break-even for {name}: {bound:.0f} m; commitments beyond it: {share:.1f} %")


if __name__ == "__main__":
    sys.exit(run(main))

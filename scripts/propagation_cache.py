"""CPU time of one decision-engine update with and without the eq. 24 cache, printed on
stdout (docs/studies/15-performance-history.md, *the propagation cache*).

    python scripts/propagation_cache.py [E]      # E envs in the rollout (default 64)

Collects one rollout of the untrained STA-GRL at N = 30, lambda = 0.6, times building the
cache, then `decision_update` (default PPOConfig) twice without and twice with it, each from
the same copies of the networks, on one thread. ``--set KEY=VALUE`` overrides a
ScenarioConfig field (e.g. ``horizon=50``).
"""

from __future__ import annotations

import copy
import sys
import time
from collections.abc import Sequence

import torch
from _common import UsageError, add_scenario, parser, run, scenario

from stagrl.algorithms.ppo import PPOConfig, ValueNormalizer, decision_update, prepare_decisions
from stagrl.env.swarm_env import SwarmEnv
from stagrl.experiments.train import Learner, collect_decisions
from stagrl.models import make_actor, make_critic


def main(argv: Sequence[str] | None = None) -> None:
    p = parser(__file__, __doc__)
    p.add_argument("envs", type=int, nargs="?", default=64, metavar="E", help="envs (64)")
    add_scenario(p, agents=False)
    args = p.parse_args(argv)
    if args.envs < 1:
        raise UsageError(f"E must be at least 1, got {args.envs}")
    cfg = scenario(args)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    actor, critic = make_actor(None, cfg), make_critic(None, cfg)

    def learner() -> Learner:
        a, c = copy.deepcopy(actor), copy.deepcopy(critic)
        return Learner(a, c, torch.optim.Adam(a.parameters()), torch.optim.Adam(c.parameters()),
                       ValueNormalizer(), torch.Generator().manual_seed(0))  # fmt: skip

    e = args.envs
    start = time.process_time()
    rollout, _ = collect_decisions(SwarmEnv(cfg, num_envs=e), learner(), list(range(e)))
    cache = rollout.propagation
    shape = None if cache is None else tuple(cache[0].shape)  # (3, nonzeros)
    print(f"collect {time.process_time() - start:.2f} CPU s; cache {shape}")
    with torch.no_grad():
        start = time.process_time()
        rollout.cache_propagation(critic.propagation)
        print(f"building the cache {time.process_time() - start:.2f} CPU s")
    ppo = PPOConfig()
    for label, prop in [("without", None), ("with", cache)] * 2:
        rollout.propagation = prop
        net, data = learner(), copy.copy(rollout)
        prepare_decisions(data, net.value_norm, ppo)
        start = time.process_time()
        decision_update(data, net.actor, net.critic, net.actor_optim, net.critic_optim,
                        net.value_norm, net.generator, ppo)  # fmt: skip
        print(f"update {label} the cache {time.process_time() - start:.2f} CPU s")


if __name__ == "__main__":
    sys.exit(run(main))

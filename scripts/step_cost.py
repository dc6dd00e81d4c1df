"""CPU milliseconds per batched simulator step, and a digest of the episode: one line on
stdout.

    PYTHONPATH=OTHER/src python scripts/step_cost.py --steps 300 --variant default
    python scripts/step_cost.py --steps 300 --variant relay

Steps ``SwarmEnv`` (E = 256, N = 30, λ = 0.6) ``--steps`` times from the same reset, with
the actions of a fixed rule (``greedy``; ``greedy-intent`` for ``--variant relay``, which
adds one relay hop with relayed intent and the team reward), five times. Prints the median
and the lowest CPU time of ``SwarmEnv.step`` per step (``time.thread_time``: the time the
process ran, which a shared machine disturbs less than the wall clock) and a SHA-256 of
every observation, reward and final metric of the first pass: two source trees that
simulate the same bits print the same digest, so one command compares their speed and
checks their equality (run it once per tree, e.g. with ``PYTHONPATH`` set to a checkout).
``--num-envs`` and ``--repeats`` change E and the five passes.
"""

from __future__ import annotations

import hashlib
import sys
import time
from collections.abc import Sequence

import torch
from _common import UsageError, parser, run

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.policies import make_policy

VARIANTS = {
    "default": ({}, "greedy"),
    "relay": ({"relay_hops": 1, "relay_claims": True, "reward": "team"}, "greedy-intent"),
}


def step_cost(steps: int, variant: str, num_envs: int = 256, repeats: int = 5):
    """``(median ms, lowest ms, digest)`` of ``SwarmEnv.step`` over ``steps`` steps."""
    options, rule = VARIANTS[variant]
    cfg = ScenarioConfig(num_agents=30, arrival_rate=0.6, **options)
    env = SwarmEnv(cfg, num_envs=num_envs, seed=0)
    policy = make_policy(rule, cfg)
    digest = hashlib.sha256()
    times = []
    with torch.inference_mode():
        for rep in range(repeats):
            obs = env.reset(seed=0)
            policy.reset(num_envs)
            spent = 0.0
            for _ in range(steps):
                actions = policy.act(obs)
                t0 = time.thread_time()
                obs, reward, _done, _info = env.step(actions)
                spent += time.thread_time() - t0
                if rep == 0:
                    for key in sorted(obs):
                        digest.update(obs[key].numpy().tobytes())
                    digest.update(reward.numpy().tobytes())
            if rep == 0:
                for value in env.episode_metrics().values():
                    digest.update(value.numpy().tobytes())
            times.append(1e3 * spent / steps)
    times.sort()
    return times[len(times) // 2], times[0], digest.hexdigest()[:16]


def main(argv: Sequence[str] | None = None) -> None:
    ap = parser(__file__, __doc__)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--variant", choices=sorted(VARIANTS), default="default")
    ap.add_argument("--num-envs", type=int, default=256, metavar="E")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if min(args.steps, args.num_envs, args.repeats) < 1:
        raise UsageError("--steps, --num-envs and --repeats must be at least 1")
    torch.set_num_threads(1)
    median, low, digest = step_cost(args.steps, args.variant, args.num_envs, args.repeats)
    print(f"{args.variant}: {median:.3f} ms/step CPU (lowest {low:.3f}), digest {digest}")


if __name__ == "__main__":
    sys.exit(run(main))

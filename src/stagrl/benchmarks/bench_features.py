"""``stagrl bench env --scenario``: the simulator's cost of the scenario features of ours
(docs/scenario.md, *Heterogeneous fleet*, *Lossy radio*), the scenario timed without and
with them in the same run."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from stagrl.benchmarks.bench import bench_env
from stagrl.config import ScenarioConfig


def without_features(config: ScenarioConfig) -> ScenarioConfig:
    """``config`` with every scenario feature of ours off (docs/scenario.md): the plain
    scenario a feature benchmark compares with."""
    return config.replace(speed_classes=(), num_task_types=0, radio_loss=0.0, radio_latency=0)


def bench_env_features(
    scenario: ScenarioConfig,
    num_envs: Sequence[int] = (256,),
    steps: int = 300,
    seed: int = 0,
    print_fn: Callable[[str], None] | None = print,
    policy: str = "greedy",
) -> list[dict[str, float]]:
    """:func:`bench_env` on ``scenario`` without its features, then with them, in the same
    run; prints per E the ratio of agent-steps/s (features on / plain). Returns the rows of
    both, each with ``features`` (False, True) and, on the second, ``ratio``."""
    say = print_fn if print_fn is not None else (lambda _line: None)
    say("plain: the scenario without its features")
    plain = bench_env(num_envs, steps, seed=seed, print_fn=print_fn, policy=policy,
                      scenario=without_features(scenario))  # fmt: skip
    say(f"features on: {', '.join(sorted(scenario.features())) or 'none'}")
    on = bench_env(num_envs, steps, seed=seed, print_fn=print_fn, policy=policy,
                   scenario=scenario)  # fmt: skip
    for a, b in zip(plain, on, strict=True):
        a["features"], b["features"] = False, True
        b["ratio"] = b["agent_steps_per_s"] / a["agent_steps_per_s"]
        say(
            f"E={b['num_envs']}: features on keep {100 * b['ratio']:.0f}% of the plain "
            f"agent-steps/s ({b['agent_steps_per_s']:,.0f} vs {a['agent_steps_per_s']:,.0f}; "
            f"per CPU-s {100 * b['agent_steps_per_cpu_s'] / a['agent_steps_per_cpu_s']:.0f}%)"
        )
    return plain + on

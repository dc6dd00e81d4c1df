"""Simulator throughput: agent-steps per second at several batch sizes (a benchmark, not a
test; numbers depend on the machine and on ``torch.get_num_threads()``).

``stagrl bench env`` times, for each E, one ``SwarmEnv.reset`` plus ``steps`` steps with
greedy actions (resetting again whenever the horizon is reached, inside the timing).
agent-steps = E x N x steps. With ``--torchrl`` it also times the batched TorchRL env
(:class:`stagrl.env.torchrl.SwarmTorchRLEnv`, K = 32 observed and A = 128 global task
slots) on the same greedy actions through ``EnvBase.step_and_maybe_reset``: what the
wrapper adds (padding, TensorDicts, the action-mask check) is the gap between the rows.
"""

from __future__ import annotations

import math
import resource
import time
from collections.abc import Callable, Sequence

import torch

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.policies import apply, make_policy


def _time_one(
    config: ScenarioConfig, num_envs: int, steps: int, seed: int, policy_name: str = "greedy"
) -> tuple[float, float]:
    """Seconds for the first reset, and for reset + ``steps`` steps in all, with
    ``policy_name``'s actions on ``config`` as given (its ``env_config`` is not applied)."""
    env = SwarmEnv(config, num_envs=num_envs, seed=seed)
    policy = make_policy(policy_name, config)
    t0 = time.perf_counter()
    obs = env.reset()
    policy.reset(num_envs)
    t_reset = time.perf_counter() - t0
    for _ in range(steps):
        obs, _reward, done, _info = apply(env, policy, obs)
        if bool(done.all()):
            obs = env.reset()
            policy.reset(num_envs)
    return t_reset, time.perf_counter() - t0


def _time_torchrl(
    config: ScenarioConfig, num_envs: int, steps: int, seed: int
) -> tuple[float, float]:
    """:func:`_time_one` for :class:`SwarmTorchRLEnv`: greedy actions from the wrapped
    simulator's observation, stepped through TorchRL."""
    from stagrl.env.torchrl import GROUP, SwarmTorchRLEnv

    env = SwarmTorchRLEnv(config, num_envs=num_envs, seed=seed)
    policy = make_policy("greedy", env.cfg)
    t0 = time.perf_counter()
    td = env.reset()
    policy.reset(num_envs)
    t_reset = time.perf_counter() - t0
    for _ in range(steps):
        obs = env.sim._obs
        # committed agents get 0, the only action the TorchRL mask allows them
        td.set((GROUP, "action"), torch.where(obs["free"], policy.act(obs), 0))
        _out, td = env.step_and_maybe_reset(td)
        if env.sim.steps == 0:  # the batch was reset
            policy.reset(num_envs)
    return t_reset, time.perf_counter() - t0


def bench_env(
    num_envs: Sequence[int] = (1, 64, 256),
    steps: int = 300,
    num_agents: int = 30,
    arrival_rate: float = 0.6,
    seed: int = 0,
    print_fn: Callable[[str], None] | None = print,
    torchrl: bool = False,
    policy: str = "greedy",
    scenario: ScenarioConfig | None = None,
) -> list[dict[str, float]]:
    """Time ``SwarmEnv(ScenarioConfig(num_agents, arrival_rate))`` with ``policy``'s
    actions (greedy by default) on the scenario its ``env_config`` asks for
    (``least-cost-reach``: one relay hop with relayed claims); ``scenario``, when given,
    replaces ``ScenarioConfig(num_agents, arrival_rate)``.

    Returns one row per E: ``num_envs``, ``steps``, ``reset_s``, ``total_s`` (reset + steps)
    and ``agent_steps_per_s`` = E x N x steps / total_s, ``cpu_s`` and
    ``agent_steps_per_cpu_s`` (the same over this process's CPU time), and ``env``
    (``"SwarmEnv"``, or ``"torchrl"`` for the rows of the TorchRL env when ``torchrl``);
    prints each row unless ``print_fn`` is None.
    """
    if not isinstance(steps, int) or isinstance(steps, bool) or steps <= 0:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    sizes = list(num_envs)
    if not sizes or any(not isinstance(e, int) or isinstance(e, bool) or e <= 0 for e in sizes):
        raise ValueError(f"num_envs must be positive integers, got {sizes!r}")
    base = scenario or ScenarioConfig(num_agents=num_agents, arrival_rate=arrival_rate)
    config = make_policy(policy, base).env_config(base)
    say = print_fn if print_fn is not None else (lambda _line: None)
    with torch.inference_mode():
        _time_one(config, 1, min(steps, 10), seed, policy)  # warm-up: first-call overheads
        say(
            f"SwarmEnv N={config.num_agents} lambda={config.arrival_rate:g} "
            f"horizon={config.horizon} relay_hops={config.relay_hops}, {policy} actions, "
            f"{steps} steps, torch {torch.__version__} threads={torch.get_num_threads()}"
        )
        say(
            f"{'env':>8} {'E':>6} {'reset s':>9} {'total s':>9} {'agent-steps/s':>15} "
            f"{'per CPU-s':>12}"
        )
        timers = [("SwarmEnv", _time_one)]
        if torchrl:
            _time_torchrl(config, 1, min(steps, 10), seed)
            timers.append(("torchrl", _time_torchrl))
        rows = []
        for e in sizes:
            for name, timer in timers:
                cpu0 = time.process_time()
                if timer is _time_one:
                    t_reset, total = timer(config, e, steps, seed, policy)
                else:
                    t_reset, total = timer(config, e, steps, seed)
                cpu = time.process_time() - cpu0
                rate = e * config.num_agents * steps / total
                cpu_rate = e * config.num_agents * steps / max(cpu, 1e-9)
                rows.append(
                    {
                        "env": name,
                        "num_envs": e,
                        "steps": steps,
                        "reset_s": t_reset,
                        "total_s": total,
                        "agent_steps_per_s": rate,
                        "cpu_s": cpu,
                        "agent_steps_per_cpu_s": cpu_rate,
                    }
                )
                say(
                    f"{name:>8} {e:>6} {t_reset:>9.3f} {total:>9.3f} {rate:>15,.0f} "
                    f"{cpu_rate:>12,.0f}"
                )
    return rows


PAPER_AGENTS = 30  # the paper's fleet: 30 agents in a 2 km x 2 km world
PAPER_WORLD = 2000.0  # m


def scaled_config(num_agents: int, arrival_rate: float = 0.6) -> ScenarioConfig:
    """The paper's scenario grown with the fleet (the ``scaled-n*`` presets): the world's
    area in proportion to N at the paper's density (world side ``2000 sqrt(N / 30)`` m,
    rounded to the metre) and the arrival rate in proportion to N (``arrival_rate`` at N =
    30)."""
    world = float(round(PAPER_WORLD * math.sqrt(num_agents / PAPER_AGENTS)))
    return ScenarioConfig(
        num_agents=num_agents,
        arrival_rate=round(arrival_rate * num_agents / PAPER_AGENTS, 6),
        world_size=world,
    )


def _memory_kib() -> tuple[int, int] | None:
    """(resident, peak resident) of this process in KiB from /proc (Linux), else None."""
    try:
        with open("/proc/self/status") as fh:
            fields = dict(line.split(":", 1) for line in fh if ":" in line)
        return int(fields["VmRSS"].split()[0]), int(fields["VmHWM"].split()[0])
    except (OSError, KeyError, ValueError):
        return None


def _reset_peak() -> bool:
    """Reset the kernel's peak-RSS mark of this process (Linux ``clear_refs``)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _time_scaled(config: ScenarioConfig, num_envs: int, steps: int, seed: int, policy_name: str):
    """One row of :func:`bench_env_scale`: CPU and wall seconds of reset + ``steps`` steps,
    peak RSS during them and the RSS before the env existed (bytes; peak 0 if unknown)."""
    import gc

    gc.collect()
    before = _memory_kib()
    fresh = _reset_peak()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    _time_one(config, num_envs, steps, seed, policy_name)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    after = _memory_kib()
    if before is not None and after is not None and fresh:
        return cpu, wall, 1024 * after[1], 1024 * before[0]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # process-wide peak
    return cpu, wall, peak, peak


def bench_env_scale(
    agents: Sequence[int] = (30, 100, 300, 1000, 3000, 10000),
    steps: int = 300,
    env_agents: int = 7680,
    arrival_rate: float = 0.6,
    policy: str = "least-cost-reach",
    relay: Sequence[bool] = (False, True),
    seed: int = 0,
    print_fn: Callable[[str], None] | None = print,
) -> list[dict[str, float]]:
    """Cost per agent-step as the fleet grows: for each N in ``agents`` (N = 30 always runs
    first, as the reference) and each relay setting, ``steps`` steps (observations built
    every step) of E = max(1, ``env_agents`` // N) envs of :func:`scaled_config` with
    ``policy``'s actions, relay on = one hop with relayed claims (the policy's
    ``env_config`` is not applied, so relay off is the paper's observation).

    Returns one row per (N, relay): ``num_agents``, ``num_envs``, ``relay``, ``steps``,
    ``cpu_s``, ``wall_s``, ``us_per_agent_step`` (CPU µs per agent-step), ``ratio`` (that
    over N = 30's with the same relay setting, same run), ``peak_rss`` (bytes) and
    ``bytes_per_agent`` = (peak RSS during the row - RSS before it) / (E x N)."""
    if not isinstance(steps, int) or isinstance(steps, bool) or steps <= 0:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    sizes = list(agents)
    if not sizes or any(not isinstance(n, int) or isinstance(n, bool) or n <= 0 for n in sizes):
        raise ValueError(f"agents must be positive integers, got {sizes!r}")
    if not isinstance(env_agents, int) or isinstance(env_agents, bool) or env_agents <= 0:
        raise ValueError(f"env_agents must be a positive integer, got {env_agents!r}")
    sizes = [PAPER_AGENTS] + [n for n in dict.fromkeys(sizes) if n != PAPER_AGENTS]
    say = print_fn if print_fn is not None else (lambda _line: None)

    def setting(n: int, on: bool) -> ScenarioConfig:
        cfg = scaled_config(n, arrival_rate)
        return cfg.replace(relay_hops=1, relay_claims=True) if on else cfg

    rows: list[dict[str, float]] = []
    ref: dict[bool, float] = {}
    with torch.inference_mode():
        for on in relay:  # warm-up: first-call overheads
            _time_one(setting(PAPER_AGENTS, on), 1, min(steps, 10), seed, policy)
        say(
            f"SwarmEnv scaled (world 2000 sqrt(N/30) m, lambda {arrival_rate:g} N/30), "
            f"{policy} actions, observations every step, {steps} steps, E = max(1, "
            f"{env_agents} // N), torch threads={torch.get_num_threads()}"
        )
        say(
            f"{'N':>6} {'E':>4} {'relay':>5} {'cpu s':>8} {'wall s':>8} {'us/agent-step':>14} "
            f"{'x N=30':>7} {'peak RSS MiB':>13} {'bytes/agent':>12}"
        )
        for n in sizes:
            e = max(1, env_agents // n)
            for on in relay:
                cpu, wall, peak, before = _time_scaled(setting(n, on), e, steps, seed, policy)
                us = 1e6 * cpu / (e * n * steps)
                ref.setdefault(on, us)
                row = {
                    "num_agents": n,
                    "num_envs": e,
                    "relay": on,
                    "steps": steps,
                    "cpu_s": cpu,
                    "wall_s": wall,
                    "us_per_agent_step": us,
                    "ratio": us / ref[on],
                    "peak_rss": peak,
                    "bytes_per_agent": (peak - before) / (e * n),
                }
                rows.append(row)
                say(
                    f"{n:>6} {e:>4} {'on' if on else 'off':>5} {cpu:>8.2f} {wall:>8.2f} "
                    f"{us:>14.3f} {row['ratio']:>7.2f} {peak / 2**20:>13.0f} "
                    f"{row['bytes_per_agent']:>12,.0f}"
                )
    return rows


def bench_policy(
    name: str = "stagrl",
    num_agents: int = 60,
    arrival_rate: float = 0.6,
    warmup_steps: int = 100,
    repeats: int = 200,
    checkpoint: str | None = None,
    seed: int = 0,
    print_fn: Callable[[str], None] | None = print,
) -> dict[str, float]:
    """Decision latency: one ``act`` for ONE env (all its agents), after ``warmup_steps``
    greedy steps so the observation is realistic. Times ``repeats`` calls on that same
    observation (the recurrent state advances each call) and reports p50/p90 in ms."""
    if not isinstance(repeats, int) or isinstance(repeats, bool) or repeats <= 0:
        raise ValueError(f"repeats must be a positive integer, got {repeats!r}")
    config = ScenarioConfig(num_agents=num_agents, arrival_rate=arrival_rate)
    kwargs = {"checkpoint": checkpoint} if checkpoint is not None else {}
    policy = make_policy(name, config, **kwargs)
    env = SwarmEnv(policy.env_config(config), num_envs=1, seed=seed)
    greedy = make_policy("greedy", config)
    with torch.inference_mode():
        obs = env.reset()
        for _ in range(warmup_steps):
            obs, *_ = apply(env, greedy, obs)
        policy.reset(1, [seed])
        times = []
        for _ in range(repeats + 10):
            t0 = time.perf_counter()
            policy.act(obs)
            times.append(time.perf_counter() - t0)
    ms = sorted(1000.0 * t for t in times[10:])  # the first calls warm caches up
    row = {
        "p50_ms": ms[len(ms) // 2],
        "p90_ms": ms[int(0.9 * (len(ms) - 1))],
        "observed_k": int(obs["task_mask"].shape[-1]),
    }
    if print_fn is not None:
        print_fn(
            f"{name}: one env, N={num_agents}, lambda={arrival_rate:g}, K={row['observed_k']} "
            f"observed slots, torch threads={torch.get_num_threads()}: "
            f"p50 {row['p50_ms']:.2f} ms, p90 {row['p90_ms']:.2f} ms over {repeats} calls"
        )
    return row


def bench_train(
    algo: str = "stagrl",
    num_envs: int | None = None,
    iterations: int = 3,
    num_agents: int = 30,
    arrival_rate: float = 0.6,
    changes: dict | None = None,
    seed: int = 0,
    print_fn: Callable[[str], None] | None = print,
    recipe: str | None = None,
) -> dict[str, float]:
    """End-to-end training throughput of ``algo`` (``stagrl``, ``mappo``, ``maddpg``).

    Runs ``1 + iterations`` training iterations in a temporary folder (no evaluation; the
    first is a warm-up and is not counted) and reports, over the timed ones: env
    agent-steps per wall second and per CPU second of this process (rollout + update +
    logging + checkpoint), the split rollout / update / other, decisions per second, and the
    simulator's own agent-steps/s (:func:`bench_env`) at the same E, N, lambda with the
    ratio. ``changes``: trainer config fields (``--ppo`` / ``--maddpg`` key=value).
    ``recipe`` (``stagrl`` only, ``stagrl train --recipe``): its scenario, PPO, actor and
    critic settings, with no imitation iterations (``bc_iterations = 0``: every timed
    iteration is a PPO one); the simulator row then runs the recipe's scenario too."""
    import csv
    import tempfile
    from pathlib import Path

    from stagrl.experiments.train import train as run

    if not isinstance(iterations, int) or isinstance(iterations, bool) or iterations <= 0:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    scenario, cfg, actor_cfg, critic_cfg = _train_configs(
        algo, num_envs, num_agents, arrival_rate, changes, recipe
    )
    e = cfg.num_envs
    with tempfile.TemporaryDirectory(prefix="stagrl-bench-") as tmp:
        cpu0, wall0 = time.process_time(), time.perf_counter()
        run(algo, scenario, cfg, actor_cfg, critic_cfg, Path(tmp), iterations=1 + iterations,
            seed=seed, progress=False, eval_every=0, checkpoint_every_s=1e9)  # fmt: skip
        cpu_total, wall_total = time.process_time() - cpu0, time.perf_counter() - wall0
        with (Path(tmp) / "progress.csv").open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    timed = rows[1:]
    wall = float(timed[-1]["wall_s"]) - float(rows[0]["wall_s"])
    rollout = sum(float(r["time/rollout_s"]) for r in timed)
    update = sum(float(r["time/update_s"]) for r in timed)
    steps = (int(timed[-1]["env_steps"]) - int(rows[0]["env_steps"])) * num_agents
    frac = [float(r["decision_fraction"]) for r in timed if r.get("decision_fraction")]
    decisions = steps * (sum(frac) / len(frac)) if frac else float("nan")
    # CPU seconds of the timed iterations: the whole run's CPU time scaled by their share of
    # its wall time (the warm-up and setup are not timed)
    cpu = cpu_total * wall / wall_total
    env_rate = bench_env([e], steps=300, seed=seed, print_fn=None, scenario=scenario)
    env_rate = env_rate[0]["agent_steps_per_s"]
    row = {
        "agent_steps_per_s": steps / wall,
        "agent_steps_per_cpu_s": steps / cpu,
        "rollout_s": rollout,
        "update_s": update,
        "other_s": wall - rollout - update,
        "decisions_per_s": decisions / wall,
        "env_agent_steps_per_s": env_rate,
        "ratio": env_rate / (steps / wall),
        "iterations": iterations,
        "num_envs": e,
    }
    if print_fn is not None:
        head = f"train {algo}{f' --recipe {recipe}' if recipe else ''}: N={num_agents} "
        _print_train_row(print_fn, row, head + f"lambda={arrival_rate:g} E={e}", wall)
    return row


def _train_configs(algo, num_envs, num_agents, arrival_rate, changes, recipe) -> tuple:
    """(scenario, trainer config, actor config, critic config) of :func:`bench_train`."""
    from stagrl.experiments.trainers import config_class

    config_cls = config_class(algo)
    scenario = ScenarioConfig(num_agents=num_agents, arrival_rate=arrival_rate)
    fields_: dict = {}
    actor_cfg = critic_cfg = None
    if recipe is not None:
        from stagrl.experiments.train import recipe as get_recipe
        from stagrl.models import ActorConfig, CriticConfig

        if algo != "stagrl":
            raise ValueError(f"recipe applies to stagrl, not {algo}")
        chosen = get_recipe(recipe)
        scenario = scenario.replace(**chosen.scenario)
        fields_ = {k: v for k, v in chosen.ppo.items() if k != "bc_teacher"}
        fields_["bc_iterations"] = 0
        actor_cfg = ActorConfig.from_dict(chosen.actor)
        critic_cfg = CriticConfig.from_dict(chosen.critic)
    fields_.update(changes or {})
    if num_envs is not None:
        fields_["num_envs"] = num_envs
    cfg = config_cls.from_dict(fields_)
    return scenario, cfg, actor_cfg, critic_cfg


def _print_train_row(say: Callable[[str], None], row: dict, head: str, wall: float) -> None:
    """The lines :func:`bench_train` prints for ``row`` (``head``: the run it timed;
    ``wall``: its timed seconds)."""
    iterations, e = row["iterations"], row["num_envs"]
    rollout, update = row["rollout_s"], row["update_s"]
    env_rate = row["env_agent_steps_per_s"]
    say(
        f"{head}, {iterations} timed "
        f"iterations after 1 warm-up, torch threads={torch.get_num_threads()}"
    )
    say(
        f"  end to end   {row['agent_steps_per_s']:>12,.0f} agent-steps/s "
        f"({row['agent_steps_per_cpu_s']:,.0f} per CPU second of this process)"
    )
    say(
        f"  split        rollout {rollout:.1f} s, update {update:.1f} s, "
        f"other {row['other_s']:.1f} s of {wall:.1f} s"
    )
    say(f"  decisions    {row['decisions_per_s']:>12,.0f} per second")
    say(
        f"  simulator    {env_rate:>12,.0f} agent-steps/s (bench env, E={e}, greedy): "
        f"{row['ratio']:.1f}x training"
    )


def peak_rss_bytes() -> int:
    """This process's peak resident set size so far (Linux ``ru_maxrss`` is in KiB)."""
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def bench_evaluate(
    policies: Sequence[str] = ("stagrl-complete",),
    baseline: str = "least-cost-reach",
    episodes: int = 20,
    num_agents: int = 30,
    arrival_rate: float = 0.6,
    num_envs: int = 250,
    reference: bool = False,
    seed: int = 1_000_000,
    print_fn: Callable[[str], None] | None = print,
) -> list[dict[str, float]]:
    """Evaluation cost as a user meets it: ``run_episodes`` of each allocator on the same
    ``episodes`` (batches of ``num_envs``), in µs per agent-step (episodes x horizon x N),
    each with its ratio to ``baseline`` timed in the same run. Each allocator first runs 2
    untimed episodes (numba and first-call costs). ``reference``: the learned allocators
    also run with the reference forward (``packed=False``), the same decisions without the
    packed inference step. Returns one row per timed run."""
    from stagrl.experiments.evaluate import run_episodes
    from stagrl.policies import POLICIES

    config = ScenarioConfig(num_agents=num_agents, arrival_rate=arrival_rate)
    runs: list[tuple[str, dict]] = [(baseline, {})]
    for name in policies:
        runs.append((name, {}))
        if reference and getattr(POLICIES[name], "learned", False):
            runs.append((name, {"packed": False}))
    say = print_fn if print_fn is not None else (lambda _line: None)
    say(
        f"evaluate: N={num_agents} lambda={arrival_rate:g}, {episodes} episodes in batches of "
        f"{num_envs}, torch threads={torch.get_num_threads()}"
    )
    say(f"{'allocator':>34} {'s':>8} {'us/agent-step':>14} {'x ' + baseline:>22} {'TCR':>6}")
    rows: list[dict[str, float]] = []
    agent_steps = episodes * config.horizon * num_agents
    for name, kwargs in runs:
        policy = make_policy(name, config, **kwargs)
        run_episodes(policy, config, 2, seed, num_envs=2, progress=False)  # warm-up
        t0 = time.perf_counter()
        metrics = run_episodes(policy, config, episodes, seed, num_envs=num_envs, progress=False)
        seconds = time.perf_counter() - t0
        us = 1e6 * seconds / agent_steps
        ratio = us / rows[0]["us_per_agent_step"] if rows else 1.0
        label = name + (" (reference forward)" if kwargs else "")
        tcr = float(metrics["tcr"].mean())
        rows.append(
            {"allocator": label, "seconds": seconds, "us_per_agent_step": us, "ratio": ratio,
             "tcr": tcr, "peak_rss_bytes": peak_rss_bytes()}
        )  # fmt: skip
        say(f"{label:>34} {seconds:>8.2f} {us:>14.2f} {ratio:>22.2f} {tcr:>6.2f}")
    say(f"peak RSS of this process: {peak_rss_bytes() / 2**20:,.0f} MiB")
    return rows

"""The ``stagrl`` command.

::

    stagrl evaluate [--policy NAME ...] [--agents N] [--rate L] [--episodes K] [--seed S]
                    [--num-envs E] [--json PATH] [--set key=value ...]
    stagrl render --policy NAME --out episode.gif [--agents N] [--rate L] [--seed S]
                  [--steps K] [--fps F]
    stagrl bench env [--num-envs E ...] [--steps K] [--torchrl]
    stagrl bench train ALGO [--num-envs E] [--iterations K]
    stagrl train ALGO --out DIR [--agents N] [--rate L] [--minutes M | --iterations K]
                 [--ablation NAME] [--num-envs E] [--seed S] [--resume] [--ppo key=value ...]
                 [--maddpg key=value ...]
    stagrl reproduce table2|table3|table4|fig1|fig2|all [--episodes K] [--quick]
                     [--ray ADDRESS|auto] [--out DIR] [--workers W] [--checkpoint PATH]
    stagrl benchmarl --out DIR [--preset NAME] [--agents N] [--rate L] [--horizon T]
                     [--frames F] [--num-envs E] [--eval-episodes K] [--seed S]
                     [--evaluate-checkpoint PT]

Bad input of any kind ends with one line ``stagrl: error: <message>`` on stderr and exit
status 2.
"""

from __future__ import annotations

import argparse
import inspect
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch

from stagrl import __version__
from stagrl.config import ScenarioConfig
from stagrl.experiments.evaluate import (
    EVAL_SEED,
    OFFLINE_EPISODES,
    evaluate,
    format_table,
    results_payload,
    write_json,
)
from stagrl.policies import POLICIES, default_policies, make_policy

PROG = "stagrl"
EXIT_USAGE = 2


class UsageError(Exception):
    """Bad command-line input; reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    # argparse would print the usage block and exit; we want one line and to return.
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


# ---------------------------------------------------------------------- --set key=value
def parse_value(text: str) -> Any:
    """``None``/``null`` -> None, ``true``/``false`` -> bool, then int, float, else str."""
    low = text.strip().lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> ``{key: parsed value}`` (``ValueError`` on bad items)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        if key in out:
            raise ValueError(f"--set {key} given twice")
        out[key] = parse_value(value.strip())
    return out


def build_config(args: argparse.Namespace) -> ScenarioConfig:
    """ScenarioConfig defaults, then ``--agents`` / ``--rate``, then ``--set``."""
    overrides = parse_set(args.set or [])
    for flag, key in (("--agents", "num_agents"), ("--rate", "arrival_rate")):
        value = getattr(args, key)
        if value is None:
            continue
        if key in overrides and overrides[key] != value:
            raise ValueError(f"{flag} {value} conflicts with --set {key}={overrides[key]}")
        overrides[key] = value
    return ScenarioConfig.from_dict(overrides)


def _fields_epilog() -> str:
    lines = ["ScenarioConfig fields for --set key=value (default in brackets):"]
    for f in fields(ScenarioConfig):
        lines.append(f"  {f.name:<18} {f.metadata.get('doc', '')} [{f.default!r}]")
    return "\n".join(lines)


# ---------------------------------------------------------------------- parser
def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--agents",
        dest="num_agents",
        type=int,
        default=None,
        metavar="N",
        help="number of UAVs N (default 30)",
    )
    p.add_argument(
        "--rate",
        dest="arrival_rate",
        type=float,
        default=None,
        metavar="L",
        help="mean task arrival rate lambda, tasks/s (default 0.6)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any ScenarioConfig field (repeatable; list below)",
    )


def _add_learned_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="PATH",
        help="checkpoint for the learned policy (default: its shipped one in checkpoints/)",
    )
    p.add_argument(
        "--sample",
        action="store_true",
        help="learned policy samples its actions (seeded per episode) instead of argmax",
    )


def parse_policy_opts(items: Sequence[str], names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``["name.key=value", ...]`` -> ``{name: {key: value}}``, each key checked against
    the allocator's constructor (``ValueError``, one line, otherwise)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        target, sep, value = item.partition("=")
        name, dot, key = target.strip().rpartition(".")
        if not sep or not dot or not name or not key:
            raise ValueError(f"--policy-opt expects NAME.KEY=VALUE, got {item!r}")
        if name not in names:
            raise ValueError(f"--policy-opt {item!r}: policy {name!r} is not being evaluated")
        params = inspect.signature(POLICIES[name].__init__).parameters
        allowed = [k for k in params if k not in ("self", "config")]
        if key not in allowed:
            raise ValueError(
                f"--policy-opt {item!r}: {name} has no option {key!r}; "
                f"options: {', '.join(allowed) or 'none'}"
            )
        if key in out.setdefault(name, {}):
            raise ValueError(f"--policy-opt {name}.{key} given twice")
        out[name][key] = parse_value(value.strip())
    return out


def _learned_kwargs(args: argparse.Namespace, names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Constructor options for the learned policies among ``names``."""
    learned = [n for n in names if POLICIES[n].learned]
    if (args.checkpoint is not None or args.sample) and not learned:
        raise ValueError("--checkpoint/--sample apply to a learned policy; none was selected")
    opts: dict[str, Any] = {"deterministic": not args.sample}
    if args.checkpoint is not None:
        opts["checkpoint"] = str(args.checkpoint)
    return {n: dict(opts) for n in learned}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="STA-GRL UAV-swarm task allocation simulator")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        metavar="T",
        help="torch intra-op threads (default 1: the batched ops here are small, and extra "
        "threads spin-wait badly when other jobs share the cores)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    ev = sub.add_parser(
        "evaluate",
        help="rank allocators on held-out episodes beside the paper's numbers",
        description="Evaluate allocators on episodes seed, seed+1, ... and print TCR / ART / "
        "ACR with 95%% CIs beside the paper's Table 2 / Table 3 numbers where they exist.",
        epilog=_fields_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ev.add_argument(
        "--policy",
        action="append",
        default=None,
        metavar="NAME",
        help=f"allocator (repeatable; default: every available one of {', '.join(POLICIES)})",
    )
    _add_scenario_args(ev)
    ev.add_argument(
        "--episodes",
        type=int,
        default=500,
        metavar="K",
        help="episodes per policy (default 500, as in the paper)",
    )
    ev.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED,
        metavar="S",
        help=f"first episode seed (default {EVAL_SEED}; training uses seeds below)",
    )
    ev.add_argument(
        "--num-envs",
        type=int,
        default=250,
        metavar="E",
        help="episodes run side by side (default 250)",
    )
    ev.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="also write per-episode and aggregate metrics here (atomically)",
    )
    _add_learned_args(ev)
    ev.add_argument(
        "--policy-opt",
        action="append",
        default=[],
        metavar="NAME.KEY=VALUE",
        help="constructor option of one allocator (repeatable), e.g. "
        "clairvoyant.time_limit=10, cbba.comm_radius=600, hungarian.interval=5",
    )
    ev.add_argument(
        "--offline-episodes",
        type=int,
        default=OFFLINE_EPISODES,
        metavar="K",
        help="episodes for the OR-Tools planners (clairvoyant, rolling-vrptw) when they run "
        f"as part of the default comparison (default {OFFLINE_EPISODES}; name one with "
        "--policy for all --episodes)",
    )
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")

    rd = sub.add_parser(
        "render",
        help="write a GIF of one episode",
        epilog=_fields_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rd.add_argument(
        "--policy", required=True, metavar="NAME", help=f"allocator: one of {', '.join(POLICIES)}"
    )
    rd.add_argument("--out", required=True, type=Path, metavar="PATH", help="output GIF")
    _add_learned_args(rd)
    _add_scenario_args(rd)
    rd.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED,
        metavar="S",
        help=f"episode seed (default {EVAL_SEED})",
    )
    rd.add_argument(
        "--steps",
        type=int,
        default=None,
        metavar="K",
        help="stop after K steps (default: the whole horizon)",
    )
    rd.add_argument("--fps", type=int, default=8, metavar="F", help="frames per second")
    rd.add_argument("--no-progress", action="store_true", help="no progress bar")

    pl = sub.add_parser("plot", help="figures from training logs")
    psub = pl.add_subparsers(dest="figure", required=True, metavar="FIGURE")
    pt = psub.add_parser("training", help="TCR against training wall time")
    pt.add_argument("runs", nargs="+", metavar="RUN", help="run folders (with progress.csv)")
    pt.add_argument("--out", required=True, type=Path, metavar="PNG", help="output image")
    pt.add_argument("--label", action="append", default=None, help="legend label per run")
    pt.add_argument(
        "--reference",
        action="append",
        default=[],
        metavar="NAME=TCR",
        help="horizontal reference line, e.g. hungarian=70.7 (repeatable)",
    )
    pt.add_argument(
        "--x", choices=("wall", "env_steps", "both"), default="wall",
        help="x-axis: training wall time, env steps, or both side by side (default wall)",
    )  # fmt: skip

    bn = sub.add_parser("bench", help="benchmarks")
    bsub = bn.add_subparsers(dest="target", required=True, metavar="TARGET")
    be = bsub.add_parser("env", help="simulator agent-steps/s with greedy actions")
    be.add_argument(
        "--num-envs",
        type=int,
        nargs="+",
        default=[1, 64, 256],
        metavar="E",
        help="batch sizes to time (default 1 64 256)",
    )
    be.add_argument("--steps", type=int, default=300, metavar="K", help="steps per size")
    be.add_argument("--agents", type=int, default=30, metavar="N", help="number of UAVs")
    be.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate")
    be.add_argument(
        "--torchrl",
        action="store_true",
        help="also time the batched TorchRL env on the same actions (needs stagrl[torchrl])",
    )
    bp = bsub.add_parser("policy", help="decision latency of one act() for one env")
    bp.add_argument("--policy", default="stagrl", metavar="NAME", help="allocator (stagrl)")
    bp.add_argument("--agents", type=int, default=60, metavar="N", help="number of UAVs (60)")
    bp.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate")
    bp.add_argument("--repeats", type=int, default=200, metavar="K", help="timed calls")
    bp.add_argument("--checkpoint", default=None, metavar="PATH", help="learned checkpoint")
    bt = bsub.add_parser(
        "train", help="end-to-end training throughput and its split, beside the simulator's"
    )
    bt.add_argument("algo", metavar="ALGO", help="stagrl, mappo or maddpg")
    bt.add_argument("--num-envs", type=int, default=None, metavar="E", help="envs per iteration")
    bt.add_argument("--iterations", type=int, default=3, metavar="K", help="timed iterations (3)")
    bt.add_argument("--agents", type=int, default=30, metavar="N", help="number of UAVs")
    bt.add_argument("--rate", type=float, default=0.6, metavar="L", help="arrival rate")
    bt.add_argument(
        "--set", dest="changes", action="append", default=[], metavar="KEY=VALUE",
        help="trainer config field (PPOConfig / MADDPGConfig), repeatable",
    )  # fmt: skip
    _add_train_parser(sub)
    _add_reproduce_parser(sub)
    _add_benchmarl_parser(sub)
    return parser


def _add_benchmarl_parser(sub: Any) -> None:
    bm = sub.add_parser(
        "benchmarl",
        help="train BenchMARL's MAPPO on the stagrl/swarm task, score it on held-out seeds",
        description="BenchMARL's MAPPO (its default hyperparameters, MLP actor and critic) on "
        "the batched TorchRL env; then argmax actions on held-out episode seeds 1000000+i. "
        "Needs stagrl[benchmarl].",
    )
    bm.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    bm.add_argument("--preset", default="paper-n30-l0.6", metavar="NAME", help="scenario preset")
    bm.add_argument("--agents", type=int, default=None, metavar="N", help="override N")
    bm.add_argument("--rate", type=float, default=None, metavar="L", help="override lambda")
    bm.add_argument("--horizon", type=int, default=None, metavar="T", help="override horizon")
    bm.add_argument("--max-obs-tasks", type=int, default=16, metavar="K", help="slots (16)")
    bm.add_argument(
        "--max-global-tasks", type=int, default=128, metavar="A", help="state task slots (128)"
    )
    bm.add_argument(
        "--frames", type=int, default=96_000, metavar="F", help="training frames (96000)"
    )
    bm.add_argument(
        "--num-envs",
        type=int,
        default=20,
        metavar="E",
        help="batched envs; a batch is one horizon of each (20)",
    )
    bm.add_argument(
        "--eval-episodes", type=int, default=500, metavar="K", help="held-out episodes (500)"
    )
    bm.add_argument("--seed", type=int, default=0, metavar="S", help="training seed")
    bm.add_argument(
        "--evaluate-checkpoint",
        type=Path,
        default=None,
        metavar="PT",
        help="no training: score this checkpoint of an earlier run, write DIR/eval.json",
    )


def cmd_benchmarl(args: argparse.Namespace) -> int:
    import importlib.util

    if importlib.util.find_spec("benchmarl") is None:
        raise ValueError("stagrl benchmarl needs BenchMARL: pip install 'stagrl[benchmarl]'")
    from stagrl.experiments.benchmarl import evaluate_checkpoint, train_mappo

    for flag, value in (
        ("--frames", args.frames),
        ("--num-envs", args.num_envs),
        ("--eval-episodes", args.eval_episodes),
    ):
        if value <= 0:
            raise ValueError(f"{flag} must be a positive integer, got {value}")
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} is a file; expected a folder")
    if args.evaluate_checkpoint is not None:
        evaluate_checkpoint(args.evaluate_checkpoint, args.out, eval_episodes=args.eval_episodes)
        return 0
    task = {
        "preset": args.preset,
        "num_agents": args.agents,
        "arrival_rate": args.rate,
        "horizon": args.horizon,
        "max_obs_tasks": args.max_obs_tasks,
        "max_global_tasks": args.max_global_tasks,
    }
    from stagrl.experiments.benchmarl import scenario_of

    scenario_of(task)  # bad preset or override: fail before BenchMARL starts
    train_mappo(
        task,
        args.out,
        frames=args.frames,
        num_envs=args.num_envs,
        eval_episodes=args.eval_episodes,
        seed=args.seed,
    )
    return 0


# ---------------------------------------------------------------------- commands
def _check_out_path(path: Path, flag: str) -> None:
    """Fail before a long run, not after it, when the output cannot be written there."""
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; expected a file path")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{flag} {path}: folder {parent} does not exist")


def cmd_evaluate(args: argparse.Namespace) -> int:
    config = build_config(args)
    names = args.policy if args.policy else default_policies()
    unknown = [n for n in names if n not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policy {unknown[0]!r}; known: {', '.join(POLICIES)}")
    if args.json is not None:
        _check_out_path(args.json, "--json")
    # a bar on a terminal; one line per iteration in a log (nohup ... > log)
    progress: bool | str = False if args.no_progress else (sys.stderr.isatty() or "lines")
    if args.offline_episodes <= 0:
        raise ValueError(f"--offline-episodes must be > 0, got {args.offline_episodes}")
    t0 = time.perf_counter()
    kwargs = _learned_kwargs(args, names)
    for name, opts in parse_policy_opts(args.policy_opt, names).items():
        kwargs.setdefault(name, {}).update(opts)
    # the planners take seconds per episode: in the default comparison they run on the
    # first --offline-episodes episodes only (the same seeds as everyone's first ones)
    short = [
        n
        for n in names
        if not args.policy and POLICIES[n].slow and args.episodes > args.offline_episodes
    ]
    full = [n for n in names if n not in short]
    results = evaluate(
        full, config, args.episodes, args.seed, args.num_envs, progress, policy_kwargs=kwargs
    )
    if short:
        results.update(
            evaluate(
                short,
                config,
                args.offline_episodes,
                args.seed,
                args.num_envs,
                progress,
                policy_kwargs=kwargs,
            )
        )
        results = {n: results[n] for n in names}
    wall = time.perf_counter() - t0
    print(format_table(results, config, args.episodes, args.seed))
    for n in short:
        print(
            f"{n}: first {args.offline_episodes} episodes only (OR-Tools planner; "
            f"`--policy {n}` evaluates all {args.episodes})"
        )
    for n, r in results.items():
        plan = r.get("plan")
        if plan:
            print(
                f"{n}: plan's own predicted TCR {plan['predicted_tcr']:.1f}%, solver "
                f"{plan['solve_seconds']:.2f} s per episode, time limit hit in "
                f"{plan['hit_time_limit']:.0f} episodes"
            )
        solver = r.get("solver")
        if solver:
            print(
                f"{n}: {solver['solves']:.0f} re-plans, {solver['solve_seconds']:.3f} s each "
                f"on average (max {solver['max_solve_seconds']:.2f} s), time limit hit in "
                f"{solver['hit_time_limit']:.0f}"
            )
    times = ", ".join(f"{name} {r['seconds']:.1f} s" for name, r in results.items())
    print(f"wall time: {times}; total {wall:.1f} s")
    if args.json is not None:
        payload = results_payload(
            results,
            config,
            args.episodes,
            args.seed,
            args.num_envs,
            extra={"argv": list(args.argv)},
        )
        try:
            write_json(args.json, payload)
        except OSError as exc:
            raise ValueError(f"cannot write --json {args.json}: {exc}") from exc
        print(f"wrote {args.json}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    config = build_config(args)
    if args.policy not in POLICIES:
        raise ValueError(f"unknown policy {args.policy!r}; known: {', '.join(POLICIES)}")
    policy = make_policy(
        args.policy, config, **_learned_kwargs(args, [args.policy]).get(args.policy, {})
    )
    if args.steps is not None and args.steps <= 0:
        raise ValueError(f"--steps must be a positive integer, got {args.steps}")
    if args.fps <= 0:
        raise ValueError(f"--fps must be a positive integer, got {args.fps}")
    _check_out_path(args.out, "--out")
    try:
        from stagrl.env.render import render_episode
    except ImportError as exc:
        raise ValueError(f"rendering is unavailable: {exc}") from exc
    # a bar on a terminal; one line per iteration in a log (nohup ... > log)
    progress: bool | str = False if args.no_progress else (sys.stderr.isatty() or "lines")
    try:
        info = render_episode(
            config,
            policy,
            args.seed,
            args.out,
            max_steps=args.steps,
            fps=args.fps,
            progress=progress,
        )
    except OSError as exc:
        raise ValueError(f"cannot write --out {args.out}: {exc}") from exc
    print(f"wrote {args.out}")
    for key, value in (info or {}).items():
        if isinstance(value, float):
            print(f"  {key}: {value:.2f}")
        elif isinstance(value, int | str | bool):
            print(f"  {key}: {value}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from stagrl.experiments.bench import bench_env, bench_policy, bench_train

    if args.target == "train":
        from stagrl.algorithms import ALGORITHMS

        if args.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {args.algo!r}; known: {', '.join(ALGORITHMS)}")
        bench_train(
            args.algo, args.num_envs, args.iterations, args.agents, args.rate,
            parse_set(args.changes),
        )  # fmt: skip
        return 0
    if args.target == "policy":
        if args.policy not in POLICIES:
            raise ValueError(f"unknown policy {args.policy!r}; known: {', '.join(POLICIES)}")
        bench_policy(
            args.policy, args.agents, args.rate, repeats=args.repeats, checkpoint=args.checkpoint
        )
        return 0
    if args.torchrl:
        import importlib.util

        if importlib.util.find_spec("torchrl") is None:
            raise ValueError("--torchrl needs the torchrl package: pip install 'stagrl[torchrl]'")
    bench_env(
        num_envs=args.num_envs,
        steps=args.steps,
        num_agents=args.agents,
        arrival_rate=args.rate,
        torchrl=args.torchrl,
    )
    return 0


def _add_train_parser(sub: Any) -> None:
    from stagrl.algorithms import ALGORITHMS
    from stagrl.algorithms.maddpg import MADDPGConfig
    from stagrl.algorithms.ppo import PPOConfig
    from stagrl.experiments.train import ABLATIONS

    ppo_help = ["PPOConfig fields for --ppo key=value (default in brackets):"]
    for f in fields(PPOConfig):
        ppo_help.append(f"  {f.name:<18} {f.metadata.get('doc', '')} [{f.default!r}]")
    ppo_help.append("MADDPGConfig fields for --maddpg key=value (ALGO maddpg; one iteration =")
    ppo_help.append("num_envs episodes, as PPO's):")
    for f in fields(MADDPGConfig):
        ppo_help.append(f"  {f.name:<21} {f.metadata.get('doc', '')} [{f.default!r}]")
    tr = sub.add_parser(
        "train",
        help="train a learned allocator with PPO or MADDPG (checkpoint, progress.csv, TB)",
        description="Train ALGO on batched episodes; writes DIR/checkpoint.pt (atomically, "
        "every few minutes and at the end), DIR/progress.csv and DIR/tb. --minutes and "
        "--iterations count the whole run, including what ran before a --resume.",
        epilog="\n".join(ppo_help) + "\n\n" + _fields_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tr.add_argument("algo", metavar="ALGO", help=f"algorithm: one of {', '.join(ALGORITHMS)}")
    tr.add_argument("--out", required=True, type=Path, metavar="DIR", help="run folder")
    _add_scenario_args(tr)
    budget = tr.add_mutually_exclusive_group()
    budget.add_argument(
        "--minutes", type=float, default=None, metavar="M", help="train for M minutes in all"
    )
    budget.add_argument(
        "--iterations", type=int, default=None, metavar="K", help="train K iterations in all"
    )
    tr.add_argument(
        "--ablation",
        default=None,
        metavar="NAME",
        help=f"train an ablated model: one of {', '.join(ABLATIONS)}",
    )
    tr.add_argument(
        "--recipe",
        default=None,
        metavar="NAME",
        help="ALGO stagrl: 'paper' (the paper's observation, reward and training) or 'ours' "
        "(docs/training-notes.md); --set/--ppo still override it",
    )
    tr.add_argument(
        "--num-envs", type=int, default=None, metavar="E", help="episodes per iteration (64)"
    )
    tr.add_argument("--seed", type=int, default=0, metavar="S", help="training seed (default 0)")
    tr.add_argument(
        "--ppo",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any PPOConfig field (repeatable; list below)",
    )
    tr.add_argument(
        "--maddpg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any MADDPGConfig field (ALGO maddpg; repeatable; list below)",
    )
    tr.add_argument(
        "--eval-every", type=int, default=10, metavar="K", help="evaluate every K iterations"
    )
    tr.add_argument(
        "--eval-episodes", type=int, default=16, metavar="K", help="episodes per evaluation"
    )
    tr.add_argument(
        "--checkpoint-minutes",
        type=float,
        default=5.0,
        metavar="M",
        help="write the checkpoint at least every M minutes (default 5)",
    )
    tr.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in DIR; omitted scenario/PPO/ablation options are taken from "
        "its checkpoint, given ones must match it",
    )
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")


def cmd_train(args: argparse.Namespace) -> int:
    from stagrl.algorithms import get_algorithm
    from stagrl.algorithms.ppo import PPOConfig
    from stagrl.experiments.train import apply_ablation, train

    spec = get_algorithm(args.algo)
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} is a file; expected a folder")
    chosen = None
    if args.recipe is not None:
        from stagrl.experiments.train import recipe

        if args.algo != "stagrl":
            raise ValueError(f"--recipe applies to stagrl, not {args.algo}")
        chosen = recipe(args.recipe)
        # the recipe's settings, except those the user's --set / --ppo give
        for flag, given, changes in (
            ("set", args.set, chosen.scenario),
            ("ppo", args.ppo, chosen.ppo),
        ):
            mine = set(parse_set(given or []))
            extra = [f"{k}={v}" for k, v in changes.items() if k not in mine]
            setattr(args, flag, extra + list(given or []))
    # on --resume, what is not given comes from the checkpoint (None)
    scenario_given = args.num_agents is not None or args.arrival_rate is not None or args.set
    scenario = build_config(args) if scenario_given or not args.resume else None
    # the trainer's own config: --ppo (PPO algorithms) or --maddpg (MADDPG)
    run: Any = train
    flag, given, wrong, config_cls = "--ppo", args.ppo, args.maddpg, PPOConfig
    if spec.trainer == "maddpg":
        from stagrl.algorithms.maddpg import MADDPGConfig
        from stagrl.experiments.train_maddpg import train_maddpg

        run, config_cls = train_maddpg, MADDPGConfig
        flag, given, wrong = "--maddpg", args.maddpg, args.ppo
    if wrong:
        other = "--ppo" if flag == "--maddpg" else "--maddpg"
        raise ValueError(f"{other} does not apply to {args.algo}; use {flag}")
    ppo_changes = parse_set(given or [])
    if args.num_envs is not None:
        if "num_envs" in ppo_changes and ppo_changes["num_envs"] != args.num_envs:
            raise ValueError(f"--num-envs {args.num_envs} conflicts with {flag} num_envs=...")
        ppo_changes["num_envs"] = args.num_envs
    ppo = config_cls.from_dict(ppo_changes) if ppo_changes or not args.resume else None
    actor_cfg = critic_cfg = None
    if args.ablation is not None or not args.resume or chosen is not None:
        actor_cfg, critic_cfg = spec.actor_config(), spec.critic_config()
        if chosen is not None:
            actor_cfg = actor_cfg.replace(**chosen.actor)
            critic_cfg = critic_cfg.replace(**chosen.critic)
        actor_cfg, critic_cfg = apply_ablation(args.algo, args.ablation, actor_cfg, critic_cfg)
    if args.checkpoint_minutes <= 0:
        raise ValueError(f"--checkpoint-minutes must be > 0, got {args.checkpoint_minutes}")
    # a bar on a terminal; one line per iteration in a log (nohup ... > log)
    progress: bool | str = False if args.no_progress else (sys.stderr.isatty() or "lines")
    result = run(
        args.algo,
        scenario,
        ppo,
        actor_cfg,
        critic_cfg,
        args.out,
        minutes=args.minutes,
        iterations=args.iterations,
        seed=args.seed,
        resume=args.resume,
        progress=progress,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        checkpoint_every_s=60.0 * args.checkpoint_minutes,
    )
    last = result["last"]
    line = f"iteration {result['iteration']}, {result['env_steps']} env-steps, "
    line += f"{result['wall_s'] / 60:.1f} min"
    if "tcr" in last:
        line += f"; train TCR {last['tcr']:.1f}%"
    if "eval/tcr" in last:
        line += f"; eval TCR {last['eval/tcr']:.1f}%"
    print(line)
    print(f"wrote {result['checkpoint']}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from stagrl.experiments.plots import training_curve

    refs = {}
    for item in args.reference:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--reference expects NAME=TCR, got {item!r}")
        refs[name] = float(parse_value(value))
    path = training_curve(args.runs, args.out, labels=args.label, references=refs, x=args.x)
    print(f"wrote {path}")
    return 0


def _add_reproduce_parser(sub: Any) -> None:
    from stagrl.experiments.reproduce import DEFAULT_SHARD, QUICK_EPISODES, TARGETS

    rp = sub.add_parser(
        "reproduce",
        help="the paper's Tables 2-4 and Figures 1-2 into results/ (CSV, markdown, PNG)",
        description="Run the paper's evaluation sweeps and figures; each finished cell is "
        "written to OUT/<table>/cells/ at once, so an interrupted run resumes where it stopped.",
    )
    rp.add_argument(
        "target",
        choices=[*TARGETS, "all"],
        metavar="TARGET",
        help=f"one of {', '.join(TARGETS)}, all",
    )
    rp.add_argument(
        "--episodes",
        type=int,
        default=None,
        metavar="K",
        help=f"episodes per cell (default 500; {QUICK_EPISODES} with --quick)",
    )
    rp.add_argument(
        "--offline-episodes",
        type=int,
        default=OFFLINE_EPISODES,
        metavar="K",
        help="episodes per cell for the OR-Tools planners (clairvoyant, rolling-vrptw; "
        f"default {OFFLINE_EPISODES}, at most --episodes)",
    )
    rp.add_argument(
        "--quick",
        action="store_true",
        help="every artefact with few episodes per cell (a smoke run)",
    )
    rp.add_argument(
        "--out",
        type=Path,
        default=Path("results"),
        metavar="DIR",
        help="output folder (default results/)",
    )
    rp.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run the cells' shards as Ray tasks on the cluster at ADDRESS, or "
        "'auto': a running local cluster or a new one (needs stagrl[ray])",
    )
    rp.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="W",
        help="local worker processes without --ray (default: the usable CPUs)",
    )
    rp.add_argument(
        "--shard-size",
        type=int,
        default=DEFAULT_SHARD,
        metavar="S",
        help=f"episodes per shard, run as one batch (default {DEFAULT_SHARD})",
    )
    rp.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED,
        metavar="S",
        help=f"first episode seed (default {EVAL_SEED}; must stay >= it)",
    )
    rp.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="PATH",
        help="STA-GRL checkpoint (default: the shipped one in checkpoints/)",
    )
    rp.add_argument(
        "--checkpoint-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder of the ablation checkpoints and training logs (default checkpoints/)",
    )
    rp.add_argument(
        "--policy",
        action="append",
        default=None,
        metavar="NAME",
        help="only these allocators in Tables 2 and 3 (repeatable; default: all of them)",
    )
    rp.add_argument("--no-progress", action="store_true", help="no progress bar")


def cmd_reproduce(args: argparse.Namespace) -> int:
    from stagrl.experiments.reproduce import default_workers, reproduce

    def log(line: str) -> None:
        print(line, file=sys.stderr if line.startswith("stagrl: notice") else sys.stdout)

    unknown = [n for n in args.policy or [] if n not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policy {unknown[0]!r}; known: {', '.join(POLICIES)}")

    reproduce(
        [args.target],
        out=args.out,
        episodes=args.episodes,
        quick=args.quick,
        seed=args.seed,
        workers=default_workers() if args.workers is None else args.workers,
        shard_size=args.shard_size,
        ray_address=args.ray,
        checkpoint=args.checkpoint,
        checkpoint_dir=args.checkpoint_dir,
        threads=args.threads,
        progress=not args.no_progress and sys.stderr.isatty(),
        command="stagrl " + " ".join(args.argv),
        log=log,
        offline_episodes=args.offline_episodes,
        policies=args.policy,
    )
    return 0


COMMANDS = {
    "reproduce": cmd_reproduce,
    "plot": cmd_plot,
    "evaluate": cmd_evaluate,
    "render": cmd_render,
    "bench": cmd_bench,
    "train": cmd_train,
    "benchmarl": cmd_benchmarl,
}


def _one_line(message: str) -> str:
    return re.sub(r"\s*\n\s*", " ", str(message)).strip()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``stagrl`` command; returns the exit status (2 for bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
        args.argv = argv
        if args.threads <= 0:
            raise ValueError(f"--threads must be a positive integer, got {args.threads}")
        torch.set_num_threads(args.threads)
        return COMMANDS[args.command](args)
    except SystemExit as exc:  # --help / --version
        return exc.code if isinstance(exc.code, int) else 0
    except (UsageError, ValueError) as exc:
        print(f"{PROG}: error: {_one_line(str(exc))}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

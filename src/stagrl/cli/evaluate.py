"""``stagrl evaluate``: rank allocators on held-out episodes beside the paper's numbers."""

from __future__ import annotations

import argparse
import time
from typing import Any

from stagrl.cli.common import (
    add_learned_args,
    add_scenario_args,
    add_scenario_file_arg,
    build_config,
    check_out_path,
    check_policies,
    check_positive,
    fields_epilog,
    learned_kwargs,
    out_file,
    parse_policy_opts,
    progress_mode,
)
from stagrl.experiments.evaluate import (
    EVAL_SEED,
    OFFLINE_EPISODES,
    evaluate,
    format_table,
    results_payload,
    write_json,
)
from stagrl.experiments.leaderboard import format_leaderboard
from stagrl.limits import check_evaluation
from stagrl.outputs import lock_file
from stagrl.policies import POLICIES, default_policies
from stagrl.policies.base import check_supports, unsupported


def add_parser(sub: Any) -> None:
    ev = sub.add_parser(
        "evaluate",
        help="rank allocators on held-out episodes beside the paper's numbers",
        description="Evaluate allocators on episodes seed, seed+1, ... and print TCR / ART / "
        "ACR with 95% CIs beside the paper's Table 2 / Table 3 numbers where they exist.",
        epilog=fields_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ev.add_argument(
        "--policy",
        action="append",
        default=None,
        metavar="NAME",
        help="allocator (repeatable; default: every available one of "
        f"{', '.join(n for n, c in POLICIES.items() if not c.experimental)}; experimental "
        "(probes and superseded allocators, run only when named): "
        f"{', '.join(n for n, c in POLICIES.items() if c.experimental)})",
    )
    add_scenario_args(ev)
    add_scenario_file_arg(ev)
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
        type=out_file,
        default=None,
        metavar="PATH",
        help="also write per-episode and aggregate metrics here (atomically)",
    )
    add_learned_args(ev)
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
        default=None,
        metavar="K",
        help="episodes for the OR-Tools planners (clairvoyant, rolling-vrptw): their first K "
        f"(default: {OFFLINE_EPISODES} in the default comparison; a planner named with "
        "--policy runs all --episodes unless this is given)",
    )
    ev.add_argument(
        "--paired",
        default=None,
        metavar="NAME",
        help="also print a leaderboard ranked by TCR with each allocator's paired "
        "difference from NAME (one of the evaluated allocators) on the same episodes",
    )
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    config = build_config(args)
    names = args.policy if args.policy else default_policies()
    check_policies(names)
    skipped = []
    if not args.policy:  # the default comparison: those that handle the scenario's features
        skipped = [n for n in names if unsupported(POLICIES[n], config)]
        names = [n for n in names if n not in skipped]
    for name in names:  # a named allocator that does not handle a feature: one line, exit 2
        check_supports(POLICIES[name], config)
    if skipped:
        print(f"not run (scenario features they do not handle): {', '.join(skipped)}")
    if args.paired is not None and args.paired not in names:
        raise ValueError(f"--paired {args.paired!r} is not among the evaluated allocators")
    check_positive(args, "--episodes", "--num-envs", "--offline-episodes")
    check_positive(args, "--seed", zero=True)
    # decentralised allocators only: the local kernels' memory, not [E, N, N] / [E, N, A]
    dense = any(POLICIES[n].mode != "local" for n in names)
    dense |= config.radio or bool(config.num_task_types)  # their claims: [E, N, N] links
    check_evaluation(config, args.episodes, args.num_envs, len(set(names)), dense=dense)
    if args.json is None:
        return _evaluate(args, config, names)
    check_out_path(args.json, "--json")
    lock = lock_file(args.json, "--json")  # a second writer of the same file is refused
    try:
        return _evaluate(args, config, names)
    finally:
        lock.release(remove=True)


def _evaluate(args: argparse.Namespace, config, names: list[str]) -> int:
    progress = progress_mode(args)
    t0 = time.perf_counter()
    kwargs = learned_kwargs(args, names)
    for name, opts in parse_policy_opts(args.policy_opt, names).items():
        kwargs.setdefault(name, {}).update(opts)
    # a planner named with --policy runs on all --episodes unless --offline-episodes is
    # given; in the default comparison on the first --offline-episodes only
    offline = args.offline_episodes
    if offline is None and not args.policy:
        offline = OFFLINE_EPISODES
    results = evaluate(
        names, config, args.episodes, args.seed, args.num_envs, progress,
        policy_kwargs=kwargs, offline_episodes=offline,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    print(format_table(results, config, args.episodes, args.seed))
    if args.paired is not None:
        print()
        print(format_leaderboard(results, args.paired))
        print()
    for n, r in results.items():
        if r["episodes"] < args.episodes:
            print(
                f"{n}: first {r['episodes']} episodes only (OR-Tools planner; "
                f"`--policy {n}` without --offline-episodes evaluates all {args.episodes})"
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
    for n in results:
        if POLICIES[n].experimental:
            print(f"{n}: experimental (a probe or superseded allocator: not in the default set)")
    times = ", ".join(f"{name} {r['seconds']:.1f} s" for name, r in results.items())
    print(f"wall time: {times}; total {wall:.1f} s")
    if args.json is not None:
        payload = results_payload(
            results,
            config,
            args.episodes,
            args.seed,
            args.num_envs,
            extra={"argv": list(args.argv), "wall_s": round(wall, 3)},
        )
        try:
            write_json(args.json, payload, sort_keys=True)
        except OSError as exc:
            raise ValueError(f"cannot write --json {args.json}: {exc}") from exc
        print(f"wrote {args.json}")
    return 0

"""``stagrl reproduce``: the paper's Tables 2-4 and Figures 1-2 into results/."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from stagrl.cli.common import (
    check_out_dir,
    check_policies,
    check_positive,
    out_dir,
    progress_mode,
)
from stagrl.config import ScenarioConfig
from stagrl.experiments.evaluate import EVAL_SEED, OFFLINE_EPISODES
from stagrl.limits import check_memory, check_time, env_bytes


def add_parser(sub: Any) -> None:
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
        type=out_dir,
        default=Path("results"),
        metavar="DIR",
        help="output folder (default results/)",
    )
    _add_execution(rp, DEFAULT_SHARD)
    _add_inputs(rp)
    rp.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_execution(rp: argparse.ArgumentParser, default_shard: int) -> None:
    """Where the cells run: Ray, local workers, shard size; the first seed."""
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
        default=default_shard,
        metavar="S",
        help=f"episodes per shard, run as one batch (default {default_shard})",
    )
    rp.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED,
        metavar="S",
        help=f"first episode seed (default {EVAL_SEED}; must stay >= it)",
    )


def _add_inputs(rp: argparse.ArgumentParser) -> None:
    """Which checkpoints and allocators the tables read."""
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


def run(args: argparse.Namespace) -> int:
    from stagrl.experiments.reproduce import default_workers

    def log(line: str) -> None:
        print(line, file=sys.stderr if line.startswith("stagrl: notice") else sys.stdout)

    check_policies(args.policy or [])
    check_positive(args, "--episodes", "--offline-episodes", "--shard-size", "--workers")
    workers = default_workers() if args.workers is None else args.workers
    # the largest cell (Table 3: N = 60, lambda = 0.8), one shard in each worker at once
    episodes = args.episodes or 500
    shard = min(args.shard_size, episodes)
    largest = ScenarioConfig(num_agents=60, arrival_rate=0.8)
    check_memory(
        {"--shard-size x --workers": workers * env_bytes(shard, largest)},
        "this sweep",
    )
    check_time(float(episodes) * largest.horizon * largest.num_agents, "one cell", "--episodes")
    check_out_dir(args.out)
    try:
        _reproduce(args, workers, log)
    except KeyboardInterrupt as exc:
        why = f" by {exc.args[0]}" if exc.args else ""
        print(
            f"stagrl: interrupted{why}: the finished cells are kept in {args.out}/<table>/cells "
            "and the workers stopped; the same command goes on from there",
            file=sys.stderr, flush=True,
        )  # fmt: skip
        raise
    return 0


def _reproduce(args: argparse.Namespace, workers: int, log: Any) -> None:
    from stagrl.experiments.reproduce import reproduce

    reproduce(
        [args.target],
        out=args.out,
        episodes=args.episodes,
        quick=args.quick,
        seed=args.seed,
        workers=workers,
        shard_size=args.shard_size,
        ray_address=args.ray,
        checkpoint=args.checkpoint,
        checkpoint_dir=args.checkpoint_dir,
        threads=args.threads,
        progress=progress_mode(args),
        command="stagrl " + " ".join(args.argv),
        log=log,
        offline_episodes=args.offline_episodes,
        policies=args.policy,
    )

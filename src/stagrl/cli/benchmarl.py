"""``stagrl benchmarl``: a BenchMARL algorithm (MAPPO by default) on the stagrl/swarm task,
scored on held-out seeds (needs ``stagrl[benchmarl]``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from stagrl.cli.common import check_out_dir, out_dir, parse_set


def add_parser(sub: Any) -> None:
    bm = sub.add_parser(
        "benchmarl",
        help="train a BenchMARL algorithm on the stagrl/swarm task, score it on held-out seeds",
        description="A BenchMARL algorithm (its default hyperparameters, MLP actor and critic) "
        "on the batched TorchRL env; then argmax and sampled actions on held-out episode seeds "
        "1000000+i. Needs stagrl[benchmarl].",
    )
    bm.add_argument(
        "--algorithm",
        default="mappo",
        metavar="NAME",
        help="a discrete-action BenchMARL algorithm: mappo, ippo, masac, isac, qmix, vdn, iql "
        "(mappo)",
    )
    bm.add_argument(
        "--loggers",
        nargs="+",
        default=["csv"],
        metavar="NAME",
        help="BenchMARL loggers: csv, tensorboard, wandb, mlflow (the last two when installed) "
        "(csv)",
    )
    bm.add_argument("--out", type=out_dir, required=True, metavar="DIR", help="output folder")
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
    bm.add_argument(
        "--experiment",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="overrides of BenchMARL's ExperimentConfig, e.g. off_policy_n_optimizer_steps=100 "
        "lr=3e-4",
    )
    bm.add_argument("--seed", type=int, default=0, metavar="S", help="training seed")
    bm.add_argument(
        "--evaluate-checkpoint",
        type=Path,
        default=None,
        metavar="PT",
        help="no training: score this checkpoint of an earlier run, write DIR/eval.json",
    )


def run(args: argparse.Namespace) -> int:
    import importlib.util

    if importlib.util.find_spec("benchmarl") is None:
        raise ValueError(
            "stagrl benchmarl needs BenchMARL: pip install -e '.[benchmarl]' in a stagrl checkout"
        )
    from stagrl.experiments.benchmarl import (
        check_experiment_overrides,
        check_loggers,
        discrete_algorithms,
        evaluate_checkpoint,
        scenario_of,
        train,
    )

    for flag, value in (
        ("--frames", args.frames),
        ("--num-envs", args.num_envs),
        ("--eval-episodes", args.eval_episodes),
    ):
        if value <= 0:
            raise ValueError(f"{flag} must be a positive integer, got {value}")
    if args.algorithm not in discrete_algorithms():
        raise ValueError(
            f"--algorithm must be a discrete-action BenchMARL algorithm "
            f"{discrete_algorithms()}, got {args.algorithm!r}"
        )
    check_loggers(args.loggers)
    try:
        overrides = parse_set(args.experiment)
    except ValueError as err:  # parse_set speaks of --set
        raise ValueError(str(err).replace("--set", "--experiment")) from None
    experiment = check_experiment_overrides(overrides)
    check_out_dir(args.out)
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
    scenario_of(task)  # bad preset or override: fail before BenchMARL starts
    train(
        task,
        args.out,
        frames=args.frames,
        algorithm=args.algorithm,
        loggers=tuple(args.loggers),
        experiment=experiment,
        num_envs=args.num_envs,
        eval_episodes=args.eval_episodes,
        seed=args.seed,
    )
    return 0

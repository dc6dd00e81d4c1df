"""``stagrl train``: train a learned allocator with its registered trainer (PPO or MADDPG;
``stagrl.experiments.trainers.TRAINERS``)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

from stagrl.algorithms import ALGORITHMS
from stagrl.cli.common import (
    add_scenario_args,
    build_config,
    check_out_dir,
    check_positive,
    fields_epilog,
    fields_help,
    out_dir,
    parse_set,
    progress_mode,
)
from stagrl.experiments.evaluate import EVAL_SEED, VALID_SEED
from stagrl.experiments.run_loop import SELECT_ON
from stagrl.experiments.train import RECIPES, Recipe


def _trainer_options() -> list[tuple[str, type, str]]:
    """(checkpoint key = flag name, config class, which algorithms) per registered trainer."""
    from stagrl.experiments.trainers import TRAINERS

    out: dict[str, tuple[str, type, str]] = {}
    for name, cls in TRAINERS.items():
        _label, key, config_cls = cls.config
        algos = [a for a, spec in ALGORITHMS.items() if spec.trainer == name]
        if key in out:  # trainers that share a config (PPOConfig) share its flag
            algos = [out[key][2], *algos]
        out[key] = (key, config_cls, " or ".join(algos))
    return list(out.values())


def add_parser(sub: Any) -> None:
    from stagrl.experiments.train import ABLATIONS

    options = _trainer_options()
    epilog: list[str] = []
    for key, config_cls, algos in options:
        width = max(18, *(len(f.name) for f in fields(config_cls)))
        title = f"{config_cls.__name__} fields for --{key} key=value (ALGO {algos}; default in "
        epilog += fields_help(title + "brackets):", config_cls, width)
    tr = sub.add_parser(
        "train",
        help="train a learned allocator with PPO or MADDPG (checkpoint, progress.csv, TB)",
        description="Train ALGO on batched episodes; writes DIR/checkpoint.pt (atomically, "
        "every few minutes and at the end), DIR/progress.csv and DIR/tb. --minutes and "
        "--iterations count the whole run, including what ran before a --resume; with "
        "neither it runs until interrupted. SIGINT and SIGTERM write the last completed "
        "iteration. One iteration is num_envs episodes, whatever the trainer.",
        epilog="\n".join(epilog) + "\n\n" + fields_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tr.add_argument("algo", metavar="ALGO", help=f"algorithm: one of {', '.join(ALGORITHMS)}")
    tr.add_argument("--out", required=True, type=out_dir, metavar="DIR", help="run folder")
    add_scenario_args(tr)
    _add_budget_args(tr)
    _add_variant_args(tr, ABLATIONS)
    _add_override_args(tr, options)
    _add_eval_args(tr)
    _add_run_args(tr)


def _add_budget_args(tr: argparse.ArgumentParser) -> None:
    """--minutes | --iterations."""
    budget = tr.add_mutually_exclusive_group()
    budget.add_argument(
        "--minutes", type=float, default=None, metavar="M", help="train for M minutes in all"
    )
    budget.add_argument(
        "--iterations", type=int, default=None, metavar="K", help="train K iterations in all"
    )


def _add_variant_args(tr: argparse.ArgumentParser, ablations) -> None:
    """What is trained: --ablation, the generalist's ranges, --eval-cell, --recipe, --config."""
    tr.add_argument(
        "--ablation",
        default=None,
        metavar="NAME",
        help=f"train an ablated model: one of {', '.join(ablations)}",
    )
    tr.add_argument(
        "--agents-range",
        type=int,
        nargs=2,
        default=None,
        metavar=("LO", "HI"),
        help="generalist (ALGO stagrl): each iteration draws N from [LO, HI]; evaluation "
        "stays on --agents",
    )
    tr.add_argument(
        "--eval-cell",
        type=float,
        nargs=2,
        action="append",
        default=None,
        metavar=("N", "L"),
        help="evaluate on this (N, lambda) cell too (repeatable): each evaluation runs "
        "--eval-episodes on every cell and logs (and --keep-best selects on) their mean; "
        "default: --agents, --rate",
    )
    tr.add_argument(
        "--rate-range",
        type=float,
        nargs=2,
        default=None,
        metavar=("LO", "HI"),
        help="generalist (ALGO stagrl): each iteration draws lambda from [LO, HI]",
    )
    tr.add_argument(
        "--recipe",
        default=None,
        metavar="NAME",
        help=f"ALGO stagrl: one of {', '.join(RECIPES)} (what each changes: docs/training-"
        "notes.md, *Recipes*); --set/--ppo/--actor/--critic still override it",
    )
    tr.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a recipe file (TOML: configs/*.toml, the shipped recipes; sections scenario, "
        "ppo, actor, critic), instead of --recipe; --set SECTION.KEY=VALUE overrides one "
        "of its fields, and --set/--ppo/--actor/--critic still override it",
    )


def _add_override_args(tr: argparse.ArgumentParser, options: list[tuple[str, type, str]]) -> None:
    """--num-envs, --seed and the trainer and model configs' KEY=VALUE overrides."""
    tr.add_argument(
        "--num-envs", type=int, default=None, metavar="E", help="episodes per iteration (64)"
    )
    tr.add_argument("--seed", type=int, default=0, metavar="S", help="training seed (default 0)")
    for key, config_cls, algos in options:
        tr.add_argument(
            f"--{key}",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help=f"override any {config_cls.__name__} field (ALGO {algos}; repeatable; list below)",
        )
    for key in ("actor", "critic"):
        tr.add_argument(
            f"--{key}",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help=f"override a field of the algorithm's {key} config (e.g. ActorConfig, "
            "CriticConfig: docs/models-notes.md; after --recipe and --ablation; repeatable)",
        )


def _add_eval_args(tr: argparse.ArgumentParser) -> None:
    """The evaluations during training and the --keep-best selection."""
    tr.add_argument(
        "--eval-every", type=int, default=10, metavar="K", help="evaluate every K iterations"
    )
    tr.add_argument(
        "--eval-episodes", type=int, default=16, metavar="K", help="episodes per evaluation"
    )
    tr.add_argument(
        "--eval-seed",
        type=int,
        default=EVAL_SEED,
        metavar="S",
        help=f"first episode seed of the evaluations (default {EVAL_SEED}: the first test "
        f"episodes; {VALID_SEED}: validation episodes no table uses)",
    )
    tr.add_argument(
        "--keep-best",
        action="store_true",
        help="also write DIR/best.pt, the checkpoint of the evaluation with the highest TCR "
        "(or --select-on; model selection: needs a validation --eval-seed, e.g. 2000000)",
    )
    tr.add_argument(
        "--select-on",
        choices=SELECT_ON,
        default="tcr",
        help="the metric --keep-best maximises (completion_rate: completed/arrived; default tcr)",
    )


def _add_run_args(tr: argparse.ArgumentParser) -> None:
    """Checkpoints, --resume and the progress bar."""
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
    tr.add_argument(
        "--allow-empty-replay",
        action="store_true",
        help="ALGO maddpg with --resume: go on with an empty replay buffer when DIR/replay.pt "
        "is missing or from another iteration (otherwise an error). replay.pt is "
        "buffer_size x ~51 kB at N = 30 (about 2.6 GB at the defaults; docs/training-notes.md)",
    )
    tr.add_argument(
        "--loggers",
        default=None,
        metavar="NAMES",
        help="comma-separated loggers beside progress.csv: tensorboard, wandb (offline unless "
        "WANDB_MODE says otherwise), mlflow; each must be installed (default: tensorboard "
        "when installed; '' for none)",
    )
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")


def _chosen_recipe(args: argparse.Namespace) -> Recipe | None:
    """The recipe of ``--recipe`` or ``--config`` (None: neither), with the dotted
    ``--set SECTION.KEY=VALUE`` items applied (and taken out of ``args.set``)."""
    from stagrl.experiments.config_files import load_config, override
    from stagrl.experiments.train import recipe

    if args.recipe is not None and args.config is not None:
        raise ValueError("--recipe and --config: give one (a recipe name or its file)")
    dotted = [item for item in args.set or [] if "." in item.partition("=")[0]]
    if args.recipe is not None:
        if args.algo != "stagrl":
            raise ValueError(f"--recipe applies to stagrl, not {args.algo}")
        chosen = recipe(args.recipe)
    elif args.config is not None:
        algo, chosen = load_config(args.config)
        if args.algo != algo:
            raise ValueError(f"--config {args.config} is a recipe for {algo}, not {args.algo}")
    elif dotted:
        raise ValueError(f"--set {dotted[0]}: SECTION.KEY needs --config or --recipe")
    else:
        return None
    args.set = [item for item in args.set or [] if item not in dotted]
    return override(chosen, parse_set(dotted), args.algo) if dotted else chosen


def _merge_recipe(args: argparse.Namespace, chosen: Recipe) -> None:
    """Put the recipe's scenario and PPO settings in ``args.set`` / ``args.ppo``, except
    those the user's --set / --ppo give."""
    for flag, changes in (("set", chosen.scenario), ("ppo", chosen.ppo)):
        given = getattr(args, flag) or []
        mine = set(parse_set(given))
        if flag == "ppo" and args.num_envs is not None:
            mine.add("num_envs")  # --num-envs wins over the recipe's
        extra = [f"{k}={v}" for k, v in changes.items() if k not in mine]
        setattr(args, flag, extra + list(given))


def _algo_config(args: argparse.Namespace, key: str, config_cls: type) -> Any:
    """The trainer's own config: --ppo (PPO algorithms) or --maddpg (MADDPG); None on
    --resume when nothing is given (it then comes from the checkpoint)."""
    from stagrl.experiments.trainers import TRAINERS

    flag = f"--{key}"
    for cls in TRAINERS.values():
        other = cls.config[1]
        if other != key and getattr(args, other):
            raise ValueError(f"--{other} does not apply to {args.algo}; use {flag}")
    changes = parse_set(getattr(args, key) or [])
    if args.num_envs is not None:
        if "num_envs" in changes and changes["num_envs"] != args.num_envs:
            raise ValueError(f"--num-envs {args.num_envs} conflicts with {flag} num_envs=...")
        changes["num_envs"] = args.num_envs
    return config_cls.from_dict(changes) if changes or not args.resume else None


def _model_configs(args: argparse.Namespace, chosen: Recipe | None) -> tuple[Any, Any]:
    """Actor and critic configs: the algorithm's defaults, then the recipe, the ablation
    and --actor / --critic; (None, None) on --resume when none is given."""
    from stagrl.algorithms import get_algorithm
    from stagrl.experiments.train import apply_ablation

    actor_cfg = critic_cfg = None
    model_changes = {key: parse_set(getattr(args, key)) for key in ("actor", "critic")}
    models_given = any(model_changes.values())
    if args.ablation is not None or not args.resume or chosen is not None or models_given:
        spec = get_algorithm(args.algo)
        actor_cfg, critic_cfg = spec.actor_config(), spec.critic_config()
        if chosen is not None:
            actor_cfg = actor_cfg.replace(**chosen.actor)
            critic_cfg = critic_cfg.replace(**chosen.critic)
        actor_cfg, critic_cfg = apply_ablation(args.algo, args.ablation, actor_cfg, critic_cfg)
        actor_cfg = actor_cfg.replace(**model_changes["actor"])
        critic_cfg = critic_cfg.replace(**model_changes["critic"])
    return actor_cfg, critic_cfg


def run(args: argparse.Namespace) -> int:
    from stagrl.experiments.train import train
    from stagrl.experiments.trainers import trainer_for

    key, config_cls = trainer_for(args.algo).config[1:]
    check_out_dir(args.out)
    check_positive(args, "--minutes", "--iterations", "--checkpoint-minutes", "--eval-episodes")
    check_positive(args, "--eval-every", "--seed", zero=True)
    if args.allow_empty_replay and key != "maddpg":
        raise ValueError(f"--allow-empty-replay applies to maddpg, not {args.algo}")
    chosen = _chosen_recipe(args)
    if chosen is not None:
        _merge_recipe(args, chosen)
    # on --resume, what is not given comes from the checkpoint (None)
    scenario_given = args.num_agents is not None or args.arrival_rate is not None or args.set
    scenario = build_config(args) if scenario_given or not args.resume else None
    algo_config = _algo_config(args, key, config_cls)
    actor_cfg, critic_cfg = _model_configs(args, chosen)
    if args.minutes is None and args.iterations is None:
        print(
            "stagrl: notice: neither --minutes nor --iterations: training runs until "
            "interrupted (Ctrl-C or SIGTERM writes the last completed iteration)",
            file=sys.stderr, flush=True,
        )  # fmt: skip
    result = train(
        args.algo,
        scenario,
        algo_config,
        actor_cfg,
        critic_cfg,
        args.out,
        minutes=args.minutes,
        iterations=args.iterations,
        seed=args.seed,
        resume=args.resume,
        progress=progress_mode(args),
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        eval_seed=args.eval_seed,
        keep_best=args.keep_best,
        select_on=args.select_on,
        eval_cells=tuple(map(tuple, args.eval_cell)) if args.eval_cell else None,
        checkpoint_every_s=60.0 * args.checkpoint_minutes,
        **({"agents_range": tuple(args.agents_range)} if args.agents_range else {}),
        **({"rate_range": tuple(args.rate_range)} if args.rate_range else {}),
        allow_empty_replay=args.allow_empty_replay,
        loggers=_loggers(args.loggers),
    )
    _print_result(result)
    return 0


def _loggers(text: str | None) -> tuple[str, ...] | None:
    """``--loggers``: names checked, and installed, before the run starts."""
    if text is None:
        return None
    from stagrl.experiments.run_log import check_loggers

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    return tuple(check_loggers(names))


def _print_result(result: dict) -> None:
    last = result["last"]
    line = f"iteration {result['iteration']}, {result['env_steps']} env-steps, "
    line += f"{result['wall_s'] / 60:.1f} min"
    if "tcr" in last:
        line += f"; train TCR {last['tcr']:.1f}%"
    if "eval/tcr" in last:
        line += f"; eval TCR {last['eval/tcr']:.1f}%"
    print(line)
    print(f"wrote {result['checkpoint']}")

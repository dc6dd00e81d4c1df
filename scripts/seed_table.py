"""Learned allocators over their training seeds beside the fixed rules: markdown tables on
stdout and (``--json``) their numbers, which scripts/frontier.py draws (docs/results.md).

    python scripts/seed_table.py --group "STA-GRL=runs/ours-n30-l0.6-s0,..." \\
        --group "STA-GRL (paper)=runs/paper-n30-l0.6-s0" --rates 0.4 0.6 0.8 1.0 \\
        --episodes 500 --other-episodes 100 --json results/seeds.json

For every cell (N = 30, each λ of ``--rates``): the fixed rules of ``--rules`` and every
seed's final checkpoint (``RUN/checkpoint.pt``, or a ``.pt`` file given in its place, e.g.
``RUN/best.pt``; argmax actions) on the same held-out
episodes (seeds 1,000,000…, or from ``--seed``; ``--episodes`` at λ = 0.6,
``--other-episodes`` elsewhere),
one thread. Prints per cell: each rule's TCR, completed/arrived, on-time rate and ACR
(mean ± 95 % CI over episodes), and for each group the mean over its seeds ± the 95 %
Student-t CI over the seeds' means, with the per-seed TCRs. ``--set KEY=VALUE``
overrides another ScenarioConfig field (e.g. ``horizon=50``).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from _common import UsageError, add_scenario, parser, run, scenario

from stagrl.env.metrics import mean_ci
from stagrl.experiments.evaluate import EVAL_SEED, evaluate
from stagrl.policies.learned import read_checkpoint

METRICS = ("tcr", "completion_rate", "on_time_rate", "acr")


def _cell(x: dict) -> str:
    return f"{x['mean']:.1f} ± {x['ci95']:.2f}"


def main(argv: Sequence[str] | None = None) -> None:
    ap = parser(__file__, __doc__)
    ap.add_argument("--group", action="append", required=True, metavar="LABEL=RUN,...")
    ap.add_argument("--rates", type=float, nargs="+", default=[0.6])
    ap.add_argument("--agents", type=int, default=30)
    add_scenario(ap, agents=False)
    ap.add_argument("--rules", nargs="+", default=["greedy-intent", "least-slack", "hungarian-dl",
                                                   "hungarian-eta"])  # fmt: skip
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--other-episodes", type=int, default=100)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=EVAL_SEED, help="first episode seed")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if min(args.episodes, args.other_episodes) < 1:
        raise UsageError("--episodes and --other-episodes must be at least 1")
    groups = {}
    for item in args.group:
        label, _, runs = item.partition("=")
        if not label or not runs:
            raise UsageError(f"--group expects LABEL=RUN,..., got {item!r}")
        groups[label] = [Path(r) for r in runs.split(",")]
        for run_dir in groups[label]:
            ckpt = run_dir if run_dir.suffix == ".pt" else run_dir / "checkpoint.pt"
            if not ckpt.is_file():
                raise UsageError(f"--group {label}: checkpoint {ckpt} not found")
    out: dict = {}
    for rate in args.rates:
        cfg = scenario(args, num_agents=args.agents, arrival_rate=rate)
        episodes = args.episodes if rate == 0.6 else args.other_episodes
        cell = out.setdefault(
            f"N={args.agents},rate={rate:g}", {"episodes": episodes, "seed": args.seed}
        )
        rules = evaluate(args.rules, cfg, episodes, args.seed, progress=False)
        cell["rules"] = {n: {m: r["summary"][m] for m in METRICS} for n, r in rules.items()}
        for label, runs in groups.items():
            seeds = []
            for run_dir in runs:
                ckpt = run_dir if run_dir.suffix == ".pt" else run_dir / "checkpoint.pt"
                algo = read_checkpoint(ckpt)["algo"]
                kw = {algo: {"checkpoint": ckpt}}  # the policy of its algorithm (stagrl, mappo)
                r = evaluate([algo], cfg, episodes, args.seed, progress=False, policy_kwargs=kw)
                seeds.append({m: r[algo]["summary"][m] for m in METRICS} | {"run": str(run_dir)})
            across = {}
            for m in METRICS:
                mean, half, n = mean_ci(np.array([s[m]["mean"] for s in seeds]))
                across[m] = {"mean": mean, "ci95": half, "n": n}
            cell[label] = {"seeds": seeds, "across_seeds": across}
        first = "" if args.seed == EVAL_SEED else f", seeds from {args.seed:,}"
        print(f"\n### N = {args.agents}, λ = {rate:g} ({episodes} episodes{first})\n")
        print(
            "| allocator | TCR (%) | completed/arrived (%) | on time (%) | ACR (%) | per seed TCR |"
        )
        print("| --- | --- | --- | --- | --- | --- |")
        for name, r in cell["rules"].items():
            print(f"| {name} | " + " | ".join(_cell(r[m]) for m in METRICS) + " | |")
        for label in groups:
            a = cell[label]["across_seeds"]
            per = ", ".join(f"{s['tcr']['mean']:.1f}" for s in cell[label]["seeds"])
            row = " | ".join(
                f"{a[m]['mean']:.1f} ± {a[m]['ci95']:.2f}" if a[m]["n"] > 1 else
                f"{a[m]['mean']:.1f}" for m in METRICS
            )  # fmt: skip
            print(f"| {label} ({len(groups[label])} seeds) | {row} | {per} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    sys.exit(run(main))

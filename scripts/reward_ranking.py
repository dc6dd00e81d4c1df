"""How the fixed allocators' returns rank under each reward preset: markdown rows on
stdout, or (``--write``) docs/scenario.md's table.

    python scripts/reward_ranking.py            # markdown rows on stdout
    python scripts/reward_ranking.py --write    # into docs/scenario.md's table
    python scripts/reward_ranking.py --team     # the team presets, w_exp = 3 (markdown rows)

Runs 100 held-out episodes (seeds 1,000,000…) of the default scenario (N = 30, λ = 0.6)
per allocator and reward setting, on one thread. A reward changes no dynamics, so TCR is
the same in every setting (checked here too). ``--episodes``, ``--rules`` and
``--set KEY=VALUE`` (a ScenarioConfig field other than the reward's) change what runs;
``--docs DIR`` writes DIR/scenario.md instead.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from _common import DOCS, UsageError, add_scenario, parser, run, scenario

from stagrl import ScenarioConfig
from stagrl.experiments.evaluate import evaluate

RULES = ("greedy", "greedy-intent", "greedy-eta", "least-slack", "hungarian-dl", "hungarian-eta")
SETTINGS = (
    ("paper", {"reward": "paper"}),
    ("tcr", {"reward": "tcr"}),
    ("tcr, w_exp 1", {"reward": "tcr", "w_exp": 1.0}),
)
# --team: the rules our recipes imitate, under the team presets at the recipes' w_exp = 3
TEAM_RULES = (
    "least-slack-yield", "least-slack-finish", "least-slack-reach", "greedy-eta",
    "hungarian-dl", "hungarian-eta",
)  # fmt: skip
TEAM_SETTINGS = (
    ("team", {"reward": "team", "w_exp": 3.0}),
    ("team-done", {"reward": "team-done", "w_exp": 3.0}),
)
EPISODES = 100


def rows(
    rules=RULES,
    settings=SETTINGS,
    completed: bool = False,
    base: ScenarioConfig | None = None,
    episodes: int = EPISODES,
) -> list[str]:
    """One markdown row per rule, highest TCR first: TCR, (with ``completed``)
    completed/arrived, then the mean team return under each setting (``base``: the
    scenario the settings change, default ScenarioConfig())."""
    torch.set_num_threads(1)
    base = base or ScenarioConfig()
    returns: dict[str, dict[str, float]] = {}
    tcr: dict[str, float] = {}
    rate: dict[str, float] = {}
    for label, changes in settings:
        res = evaluate(rules, base.replace(**changes), episodes, progress=False)
        for name, r in res.items():
            returns.setdefault(name, {})[label] = r["summary"]["return"]["mean"]
            t = r["summary"]["tcr"]["mean"]
            rate[name] = r["summary"]["completion_rate"]["mean"]
            if not np.array_equal(tcr.setdefault(name, t), t, equal_nan=True):  # nan: none resolved
                raise RuntimeError(f"{name}: TCR changed with the reward ({t} vs {tcr[name]})")
    out = []
    for name in sorted(rules, key=lambda n: -tcr[n]):
        cells = [f"{tcr[name]:.1f}"] + ([f"{rate[name]:.1f}"] if completed else [])
        cells += [f"{returns[name][label]:.1f}" for label, _ in settings]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return out


def main(argv: Sequence[str] | None = None) -> None:
    p = parser(__file__, __doc__)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="into docs/scenario.md's table")
    mode.add_argument("--team", action="store_true", help="the team presets, w_exp = 3")
    p.add_argument("--episodes", type=int, default=EPISODES)
    p.add_argument("--rules", nargs="+", default=None, help="default: the table's allocators")
    p.add_argument("--docs", type=Path, default=DOCS, help="the docs folder (default docs/)")
    add_scenario(p, agents=False)
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    base = scenario(args)
    if args.team:
        rules = args.rules or TEAM_RULES
        print("\n".join(rows(rules, TEAM_SETTINGS, True, base, args.episodes)))
        return
    lines = rows(args.rules or RULES, SETTINGS, False, base, args.episodes)
    if not args.write:
        print("\n".join(lines))
        return
    path = args.docs / "scenario.md"
    text = path.read_text()
    header = "| --- | --- | --- | --- | --- |\n"
    if header not in text:
        raise UsageError(f"{path} has no table with the header rule {header.strip()!r}")
    start = text.index(header) + len(header)
    end = text.index("\n\n", start)
    body = "\n".join(lines)
    if "RANKING_ROWS" in text:
        text = text.replace("RANKING_ROWS", body)
    else:
        text = text[:start] + body + text[end:]
    path.write_text(text)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(run(main))

"""How the fixed allocators' returns rank under each reward preset (docs/scenario.md).

    python docs/reward_ranking.py            # markdown rows on stdout
    python docs/reward_ranking.py --write    # into docs/scenario.md's table
    python docs/reward_ranking.py --team     # the team presets, w_exp = 3 (markdown rows)

Runs 100 held-out episodes (seeds 1,000,000…) of the default scenario (N = 30, λ = 0.6)
per allocator and reward setting, on one thread. A reward changes no dynamics, so TCR is
the same in every setting (checked here too).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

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


def rows(rules=RULES, settings=SETTINGS, completed: bool = False) -> list[str]:
    """One markdown row per rule, highest TCR first: TCR, (with ``completed``)
    completed/arrived, then the mean team return under each setting."""
    torch.set_num_threads(1)
    returns: dict[str, dict[str, float]] = {}
    tcr: dict[str, float] = {}
    rate: dict[str, float] = {}
    for label, changes in settings:
        res = evaluate(rules, ScenarioConfig(**changes), EPISODES, progress=False)
        for name, r in res.items():
            returns.setdefault(name, {})[label] = r["summary"]["return"]["mean"]
            t = r["summary"]["tcr"]["mean"]
            rate[name] = r["summary"]["completion_rate"]["mean"]
            if tcr.setdefault(name, t) != t:
                raise SystemExit(f"{name}: TCR changed with the reward ({t} vs {tcr[name]})")
    out = []
    for name in sorted(rules, key=lambda n: -tcr[n]):
        cells = [f"{tcr[name]:.1f}"] + ([f"{rate[name]:.1f}"] if completed else [])
        cells += [f"{returns[name][label]:.1f}" for label, _ in settings]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return out


def main() -> None:
    if "--team" in sys.argv:
        print("\n".join(rows(TEAM_RULES, TEAM_SETTINGS, completed=True)))
        return
    lines = rows()
    if "--write" not in sys.argv:
        print("\n".join(lines))
        return
    path = Path(__file__).with_name("scenario.md")
    text = path.read_text()
    header = "| --- | --- | --- | --- | --- |\n"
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
    main()

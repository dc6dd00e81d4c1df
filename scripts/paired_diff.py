"""Paired differences between two allocators of one ``stagrl evaluate --json`` file: one
line per metric on stdout.

    python scripts/paired_diff.py results/cost/test-n30-l0.6.json least-cost-reach hungarian-dl

Both allocators ran the same episodes (the JSON's ``episode_seeds``), so the difference of
each metric is taken per episode and reported as its mean ± the 95 % Student-t CI
(``stagrl.env.metrics.mean_ci``): narrower than the two CIs side by side, because the
episodes' own difficulty cancels.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from _common import UsageError, parser, run

from stagrl.env.metrics import mean_ci

METRICS = ("tcr", "completion_rate", "on_time_rate", "acr")


def main(argv: Sequence[str] | None = None) -> None:
    p = parser(__file__, __doc__)
    p.add_argument("result", type=Path, metavar="RESULT.json")
    p.add_argument("a", metavar="POLICY_A")
    p.add_argument("b", metavar="POLICY_B")
    args = p.parse_args(argv)
    path, a, b = args.result, args.a, args.b
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or "policies" not in data:
        raise UsageError(f"{path} is not a `stagrl evaluate --json` file (no 'policies')")
    policies = data["policies"]
    for name in (a, b):
        if name not in policies:
            raise UsageError(f"{path} has no policy {name!r}; it has {', '.join(policies)}")
    for metric in METRICS:
        diff = np.asarray(policies[a]["per_episode"][metric], dtype=np.float64)
        diff = diff - np.asarray(policies[b]["per_episode"][metric], dtype=np.float64)
        mean, half, n = mean_ci(diff)
        print(f"{a} - {b}  {metric:16s} {mean:+.2f} ± {half:.2f}  ({n} episodes)")


if __name__ == "__main__":
    sys.exit(run(main))

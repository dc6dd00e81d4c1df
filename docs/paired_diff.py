"""Paired differences between two allocators of one ``stagrl evaluate --json`` file.

    python docs/paired_diff.py results/cost/test-n30-l0.6.json least-cost-reach hungarian-dl

Both allocators ran the same episodes (the JSON's ``episode_seeds``), so the difference of
each metric is taken per episode and reported as its mean ± the 95 % Student-t CI
(``stagrl.env.metrics.mean_ci``): narrower than the two CIs side by side, because the
episodes' own difficulty cancels.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from stagrl.env.metrics import mean_ci

METRICS = ("tcr", "completion_rate", "on_time_rate", "acr")


def main() -> None:
    if len(sys.argv) != 4:
        raise SystemExit("usage: python docs/paired_diff.py RESULT.json POLICY_A POLICY_B")
    path, a, b = sys.argv[1:]
    policies = json.loads(open(path).read())["policies"]
    for name in (a, b):
        if name not in policies:
            raise SystemExit(f"{path} has no policy {name!r}; it has {', '.join(policies)}")
    for metric in METRICS:
        diff = np.asarray(policies[a]["per_episode"][metric], dtype=np.float64)
        diff = diff - np.asarray(policies[b]["per_episode"][metric], dtype=np.float64)
        mean, half, n = mean_ci(diff)
        print(f"{a} - {b}  {metric:16s} {mean:+.2f} ± {half:.2f}  ({n} episodes)")


if __name__ == "__main__":
    main()

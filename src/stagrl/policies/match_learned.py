"""``stagrl-match``: learned edge scores resolved by match-cover's joint matching (ours).

The centralised execution of the scores ``stagrl-auction`` bids with: every step the same
assignment problem as ``match-cover`` (:func:`~stagrl.policies.matching.match_costs`:
free agents now, agents in service from their finish, the open tasks nobody serves or
flies to; eq. 3's commitment kept; idle agents at their lattice station), with the learned
residual of :class:`~stagrl.models.stgga_scorer.STGGAScorer` (eq. 11-19, on each agent's
own star graph) taken off the pair costs::

    cost_ij = slack_ij + flight_weight * ETA_ij [+ FINISH_PENALTY] - scale * f_theta(i, j)

A pair gets a residual where the agent bids on the task in ``auction-cover``'s rule (its
slot is observed, within ``reach`` 600 m, non-negative slack: the bids ``f_theta`` was
trained on, :meth:`~stagrl.policies.auction.AuctionCoverPolicy.bids`, with the
dispatcher's service clock); the matching's other pairs keep match-cover's cost.
``scale = 0`` (or an untrained scorer, whose residual is exactly 0) is ``match-cover``.
The scorer was trained against the auction's bids, where its residual is taken at full
weight; in the matching, whose costs add up over the pairs, a quarter of it does best
(``scale = 0.25``, screened on validation episodes; 1 loses 2.6 TCR to match-cover).

With ``compare`` the policy also solves match-cover's own matching each step and counts,
over the rows (free or in service) matched in either, those whose task differs
(``departures`` / ``choices``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.models.stgga_scorer import STGGAScorer
from stagrl.models.stgga_scorer_packed import PackedScorer
from stagrl.policies.auction import AuctionCoverPolicy
from stagrl.policies.auction_learned import load_scorer
from stagrl.policies.hungarian import assign_batch
from stagrl.policies.learned import resolve_checkpoint
from stagrl.policies.matching import MatchCoverPolicy, match_costs
from stagrl.utils import is_num

# stagrl-auction's seed-0 scorer (the same file under this allocator's name)
DEFAULT_MATCH_CHECKPOINT = "checkpoints/stagrl-auction-n30-l0.6.pt"  # the same scorer


def slot_columns(obs: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[E, N, K]`` the global column (``obs["global_task_id"]``'s index) of each agent's
    slot, -1 for padding or a task the global list does not hold."""
    ids, gid = obs["task_id"], obs["global_task_id"]  # [E, N, K], [E, A]
    e, _n, _k = ids.shape
    a = gid.shape[1]
    if ids.numel() == 0 or a == 0:
        return torch.full(ids.shape, -1, dtype=torch.long)
    width = int(max(int(ids.max()), int(gid.max()))) + 2  # the last column: no task
    lookup = torch.full((e, width), -1, dtype=torch.long)  # [E, W] id -> column
    where = torch.where(gid >= 0, gid, width - 1)
    lookup.scatter_(1, where, torch.arange(a).expand(e, a))
    lookup[:, width - 1] = -1
    safe = torch.where(ids >= 0, ids, width - 1).reshape(e, -1)
    return lookup.gather(1, safe).view(ids.shape)


class LearnedMatchPolicy(MatchCoverPolicy):
    """match-cover on learned pair costs (module docstring). Options: ``checkpoint`` (a
    ``stagrl-auction`` scorer; default :data:`DEFAULT_MATCH_CHECKPOINT`), ``deterministic``
    (the learned policies' interface; the matching is deterministic), ``scale`` (default 0.25:
    the residual's weight, chosen on validation episodes, docs/studies/02-learned-scorer.md),
    ``compare`` (count departures from match-cover), ``packed``
    (default True: :class:`PackedScorer`), and match-cover's ``reach``, ``flight_weight``,
    ``finish``, ``cover``, ``travelling``. After each :meth:`act`, ``residual [E, N, K]``
    holds the scorer's output on the slots, ``pick [E, N]`` the matched columns and
    ``last_left [E, N]`` the service clock's steps left."""

    name = "stagrl-match"
    learned = True
    cost = 8.0
    algo = "stagrl-auction"  # the scorer checkpoints it loads
    default_checkpoint = DEFAULT_MATCH_CHECKPOINT
    description = "learned STGGA edge scores in match-cover's joint matching (centralised)"
    table_label = "STA-GRL scorer, matching (ours)"

    def __init__(
        self,
        config: ScenarioConfig,
        checkpoint: str | Path | None = None,
        deterministic: bool = True,
        scale: float = 0.25,
        compare: bool = False,
        packed: bool = True,
        reach: float = 0.0,
        flight_weight: float = 2.0,
        finish: bool = True,
        cover: str | None = None,
        travelling: bool = False,
        scorer: STGGAScorer | None = None,
    ) -> None:
        super().__init__(config, reach, flight_weight, finish, cover, travelling)
        flags = (("deterministic", deterministic), ("compare", compare), ("packed", packed))
        if not (is_num(scale) and 0 <= scale <= 100):
            raise ValueError(f"{self.name}: scale must be a number in [0, 100], got {scale!r}")
        self.scorer, self.checkpoint = load_scorer(self, checkpoint, scorer, flags)
        self.scale = float(scale)
        self.compare = compare
        self.packed = packed
        self.bidder = AuctionCoverPolicy(config)  # the rule's bids the scorer reads
        self._fast: PackedScorer | None = None
        self._state: dict[str, torch.Tensor] | None = None
        self.residual = torch.zeros(0)
        self.pick = np.zeros((0, config.num_agents), dtype=np.int64)
        self.last_left = np.zeros((0, config.num_agents), dtype=np.int64)
        self.choices = self.departures = 0

    @classmethod
    def available(cls) -> bool:
        return resolve_checkpoint(None, cls.default_checkpoint).is_file()

    def env_config(self, config: ScenarioConfig) -> ScenarioConfig:
        return self.bidder.env_config(config)  # the relayed slots auction-cover bids on

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        super().reset(num_envs, seeds)
        self._state = None
        self._fast = PackedScorer(self.scorer) if self.packed else None

    def scores(self, obs: dict[str, torch.Tensor], left: np.ndarray) -> torch.Tensor:
        """``[E, N, K]`` this step's residual (s) on the rule's bids (advances the scorer's
        state; ``left [E, N]``: steps until each agent is free)."""
        e, n = obs["agent"].shape[:2]
        if self.packed and self._fast is None:
            self._fast = PackedScorer(self.scorer)
        model = self._fast if self.packed else self.scorer
        if self._state is None or self._state["gru"].shape[:2] != (e, n):
            self._state = model.initial_state(e, n)
        if obs["task_id"].shape[-1]:
            base = self.bidder.bids(obs, left)  # [E, N, K]; -inf: no bid
        else:
            base = torch.zeros(obs["task_id"].shape)
        ready = torch.from_numpy(left.astype(np.float32) * self.cfg.dt)  # [E, N] s
        with torch.no_grad():
            if self.packed:
                f, self._state = self._fast.step(obs, self._state, base, ready)
            else:
                f, self._state = self.scorer(obs, self._state, base, ready)  # [E, N, K]
        return f

    def act(self, obs: dict[str, torch.Tensor]):
        left = self.clock.update(obs)  # [E, N] steps
        self.last_left = left
        cost, free, busy = match_costs(
            obs, self.cfg, left, self.flight_weight, self.reach, self.finish, self.travelling
        )  # [E, N, A]
        f = self.scores(obs, left)  # [E, N, K] s
        self.residual = f
        learned = cost
        col = slot_columns(obs)  # [E, N, K]
        at = ((f != 0) & (col >= 0)).nonzero(as_tuple=True)
        if self.scale and at[0].numel():
            learned = cost.copy()
            e_i, n_i = at[0].numpy(), at[1].numpy()
            c_i = col[at].numpy()
            delta = self.scale * f[at].double().numpy()
            learned[e_i, n_i, c_i] -= delta  # bid + f = -(cost - f); inf stays inf
        pick = assign_batch(learned)  # [E, N] column or -1
        if self.compare:
            plain = assign_batch(cost)
            rows = (free | busy) & ((pick >= 0) | (plain >= 0))
            self.choices += int(rows.sum())
            self.departures += int((rows & (pick != plain)).sum())
        self.pick = pick
        return self.assignment(obs, pick, free, busy)

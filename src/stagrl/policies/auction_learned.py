"""``stagrl-auction``: learned edge scores resolved by auction-cover's consensus auction (ours).

Each agent's bid on each slot of its star graph is ``auction-cover``'s own bid plus a
learned residual (:class:`~stagrl.models.stgga_scorer.STGGAScorer`, eq. 11-19, run on the
agent's own observation only)::

    bid_ij = -(slack_ij + flight_weight * ETA_ij) [- FINISH_PENALTY] + f_theta(i, j)

and the bids go through the same bounded CBAA rounds over the agents within
``comm_radius`` (:func:`~stagrl.policies.cbba.cbaa`), with the same rules as
``auction-cover``: agents in service bid from their finish, a travelling agent keeps its
target, slots ``auction-cover`` does not bid on get no bid, idle agents wait at their
lattice station. The residual starts at exactly 0 (the scorer's gain), so an untrained
scorer plays ``auction-cover``'s episodes. What crosses between agents is the auction's
messages, as in ``auction-cover``; the scorer reads only the agent's observation and its
own recurrent state.

With ``packed`` (default) the scorer runs on packed edges, its edge head only where a bid
carries its output (:class:`~stagrl.models.stgga_scorer_packed.PackedScorer`: the same
scores to float32 rounding); ``packed=False`` runs the reference forward.
:meth:`~LearnedAuctionPolicy.stored_state` gives the recurrent state the DAgger trainer
stores in the reference's layout either way.

With ``compare`` the policy also runs the plain auction on the base bids each step and
counts, over the agents that hold a task in either, those whose task differs
(``departures`` / ``choices``): how often the learner leaves auction-cover.
"""

from __future__ import annotations

from pathlib import Path

import torch

from stagrl.config import ScenarioConfig
from stagrl.models.stgga_scorer import STGGAScorer
from stagrl.models.stgga_scorer_packed import PackedScorer
from stagrl.policies.auction import AuctionCoverPolicy
from stagrl.policies.base import Policy
from stagrl.policies.learned import build_actor, read_checkpoint, resolve_checkpoint

DEFAULT_AUCTION_CHECKPOINT = "checkpoints/stagrl-auction-n30-l0.6.pt"


def load_scorer(
    policy: Policy, checkpoint: str | Path | None, scorer: STGGAScorer | None, flags
) -> tuple[STGGAScorer, Path | None]:
    """The learned scorer policies' common setup: ``flags`` ((name, value) pairs) checked
    to be booleans, and the scorer: ``scorer`` as given, else read from ``checkpoint`` (or
    the policy's default); returns it with the file it came from (None when given)."""
    for key, flag in flags:
        if not isinstance(flag, bool):
            raise ValueError(f"{policy.name}: {key} must be true or false, got {flag!r}")
    path = None
    if scorer is None:
        path = resolve_checkpoint(checkpoint, policy.default_checkpoint)
        scorer = build_actor(read_checkpoint(path, algo=policy.algo), f"checkpoint {path}")
    if not isinstance(scorer, STGGAScorer):
        raise ValueError(f"{policy.name}: scorer must be an STGGAScorer")
    return scorer, path


class LearnedAuctionPolicy(AuctionCoverPolicy):
    """auction-cover on learned bids (module docstring). Options: ``checkpoint`` (default
    :data:`DEFAULT_AUCTION_CHECKPOINT`), ``deterministic`` (accepted for the learned
    policies' interface; the auction is deterministic), ``compare`` (count departures from
    auction-cover), ``packed`` (default True: the packed scorer, module docstring), and
    auction-cover's ``rounds``, ``comm_radius``, ``cover``. After each :meth:`act`,
    ``residual [E, N, K]`` holds the learned part of the bids and ``base_bids [E, N, K]``
    auction-cover's (``-inf``: no bid)."""

    name = "stagrl-auction"
    learned = True
    cost = 8.0
    algo = "stagrl-auction"
    default_checkpoint = DEFAULT_AUCTION_CHECKPOINT
    description = "learned STGGA edge scores over auction-cover's bids, same consensus auction"
    table_label = "STA-GRL scorer, auction (ours)"

    def __init__(
        self,
        config: ScenarioConfig,
        checkpoint: str | Path | None = None,
        deterministic: bool = True,
        compare: bool = False,
        packed: bool = True,
        rounds: int = 3,
        comm_radius: float | None = None,
        cover: str = "lattice",
        scorer: STGGAScorer | None = None,
    ) -> None:
        super().__init__(config, rounds=rounds, comm_radius=comm_radius, cover=cover)
        flags = (("deterministic", deterministic), ("compare", compare), ("packed", packed))
        self.scorer, self.checkpoint = load_scorer(self, checkpoint, scorer, flags)
        self.compare = compare
        self.packed = packed
        self._fast: PackedScorer | None = None
        self._state: dict[str, torch.Tensor] | None = None
        self._reset_rows: torch.Tensor | None = None
        self.residual = torch.zeros(0)
        self.base_bids = torch.zeros(0)
        self.ready = torch.zeros(0)
        self.choices = self.departures = 0

    @classmethod
    def available(cls) -> bool:
        return resolve_checkpoint(None, cls.default_checkpoint).is_file()

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        super().reset(num_envs, seeds)
        self._state = None
        # the folds are taken from the scorer's current weights (a trainer updates them)
        self._fast = PackedScorer(self.scorer) if self.packed else None

    def scores(self, obs: dict[str, torch.Tensor], base: torch.Tensor, left) -> torch.Tensor:
        """``[E, N, K]`` this step's residual on the bids ``base`` (advances the scorer's
        state; ``left [E, N]``: each agent's own steps of service left)."""
        e, n = obs["agent"].shape[:2]
        if self.packed and self._fast is None:
            self._fast = PackedScorer(self.scorer)
        model = self._fast if self.packed else self.scorer
        if self._state is None or self._state["gru"].shape[:2] != (e, n):
            self._state = model.initial_state(e, n)
        self.state_before = self._state  # the state this step's scores read (training)
        self.ready = torch.as_tensor(left, dtype=torch.float32) * self.cfg.dt  # [E, N] s
        with torch.no_grad():
            if self.packed:
                f, self._state = self._fast.step(obs, self._state, base, self.ready)
            else:
                f, self._state = self.scorer(obs, self._state, base, self.ready)  # [E, N, K]
        self.residual = f
        return f

    def stored_state(self, env: torch.Tensor, agent: torch.Tensor) -> dict[str, torch.Tensor]:
        """The scorer state before this step's scores of the agents ``(env, agent)`` [D]
        each, in the reference's layout (:meth:`STGGAActor.initial_state`) with the agent
        dimension dropped: ``gru [D, H]``, ``gate [D, K', d']``, ``gate_ids [D, K']``."""
        if not self.packed:
            return {key: v[env, agent] for key, v in self.state_before.items()}
        n = self.state_before["gru"].shape[1]
        state = self._fast.encoder.reference_state(self.state_before, env * n + agent)
        return {key: v.squeeze(1) for key, v in state.items()}

    def bids(self, obs: dict[str, torch.Tensor], left) -> torch.Tensor:
        base = super().bids(obs, left)  # [E, N, K]; -inf: no bid
        self.base_bids = base
        if self.compare:
            self._base_held = self._auction(obs, base)
        f = self.scores(obs, base, left)
        return torch.where(torch.isfinite(base), base + f, base)

    def _auction(self, obs: dict[str, torch.Tensor], slot_bid: torch.Tensor) -> torch.Tensor:
        """``[E, N]`` the task ids CBAA gives on ``slot_bid`` (auction-cover's columns)."""
        from stagrl.policies.cbba import KEEP_BID, cbaa

        ids, mask, target = obs["task_id"], obs["task_mask"], obs["target"]
        e, n, _k = ids.shape
        travelling = (target >= 0) & ~obs["in_service"] & ~obs["free"]
        width = int(max(int(ids.max()), int(target.max()))) + 2
        col = torch.where(mask & torch.isfinite(slot_bid), ids, width - 1)
        bids = torch.full((e, n, width), -torch.inf)
        bids.scatter_(2, col, slot_bid)
        keep = torch.where(travelling, target, width - 1).unsqueeze(-1)
        bids.scatter_(2, keep, torch.full(keep.shape, KEEP_BID))
        bids[..., width - 1] = -torch.inf
        held, _ = cbaa(bids, self.adjacency(obs), self.rounds)
        return held

    def act(self, obs: dict[str, torch.Tensor]):
        self.base_bids = torch.full(obs["task_id"].shape, -torch.inf)  # bids() sets it
        self._base_held = None
        self._state_seen = self._state
        out = super().act(obs)
        if self._state is self._state_seen or self._state is None:  # no bids this step
            left = torch.zeros(obs["task_id"].shape[:2])
            self.scores(obs, self.base_bids, left)  # the recurrent state still advances
        if self.compare and self._base_held is not None:
            bidder = (obs["free"] | obs["in_service"]) & torch.isfinite(self.base_bids).any(-1)
            chose = bidder & ((self.held >= 0) | (self._base_held >= 0))
            self.choices += int(chose.sum())
            self.departures += int((chose & (self.held != self._base_held)).sum())
        return out

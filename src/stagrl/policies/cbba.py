"""CBAA / CBBA (Choi, Brunet & How, 2009): decentralised auctions with max-consensus.

:class:`CBBAPolicy` (``"cbba"``) is a ``mode = "local"`` allocator: every free agent bids
only on the tasks it observes (its slots of ``obs["task_id"]``, i.e. within R_obs), the
bids travel over a communication graph (agents within ``comm_radius`` of each other), and
after at most ``rounds`` synchronous rounds each free agent commits to the task it still
believes it wins (action = that task's slot + 1) or idles (0). The auction is re-run from
scratch at every decision step; nothing is carried over between steps.

Only the bundle length ``L = 1`` is implemented: the consensus-based *auction* algorithm
(CBAA), the L = 1 case of CBBA. One round (paper: Algorithm 1 then Algorithm 2):

1. *auction*: an agent holding no task looks at the tasks it may bid on whose current
   winning bid it beats (higher bid, or an equal bid from a higher agent index), takes the
   one with the highest bid, and records itself as the winner at its own bid;
2. *consensus*: each agent replaces, per task, its (winning bid, winner) pair by the best
   pair among itself and its neighbours (max bid, ties to the lower agent index); an agent
   that finds itself outbid on its task drops it and bids again in the next round.

Bid (score). Agent i's bid on task j is ``-t_ij`` with ``t_ij =``
:func:`~stagrl.policies.hungarian.travel_time` of the distance between them (the estimated
arrival time in s, from rest to rest): nearer tasks get higher bids. A task is biddable
only when ``t_ij <= tau_rem`` (it can be reached before its deadline). All agents rank a
task by the same quantity, so the auction favours, task by task, the agent that reaches it
first.

Who bids. Free agents only (the env ignores other agents' actions anyway). A travelling
agent keeps its target and announces it with a bid above every arrival-time bid, so the
free agents it reaches through the graph do not pick its task; agents in service and
grounded agents bid on nothing. Every agent relays messages.

Conflicts. With a connected graph and enough rounds CBAA converges to the sequential
greedy auction (repeatedly assign the best remaining agent-task bid) and no two agents
share a task. With ``rounds`` too few for the graph, or a disconnected graph (agents
farther apart than ``comm_radius`` see each other's tasks), two agents may both believe
they won a task and commit to it: this shows in ACR. Two agents that hear each other
directly never both keep a task after a consensus step (the worse bid sees the better one
and drops), so at the default ``comm_radius`` of 2 R_obs, where any two agents that
observe a common task are neighbours, conflicts do not arise whatever ``rounds`` is: the
round cap then costs only efficiency (agents outbid in the last round idle for a step).
With a smaller radius, agents that see a common task but are not neighbours can both win
it. Rounds stop early once no bid can change.

Implementation. A (bid, winner) message pair is compared as a single integer: per task,
the rank of the winner's bid among all agents' bids (ordered by bid, descending, then by
agent index). The ranks order exactly as the pairs do, so taking the minimum rank over the
neighbours is the paper's max-consensus with its tie rule; agent i only ever holds ranks
that reached it through the graph.
"""

from __future__ import annotations

import torch

from stagrl.config import ScenarioConfig
from stagrl.policies.base import Policy
from stagrl.policies.hungarian import travel_time

# a travelling agent's bid on its own target: above every arrival-time bid (which are <= 0)
KEEP_BID = 1.0e9


def _check_positive(name: str, value, integer: bool) -> None:
    kinds = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds) or not value > 0:
        kind = "integer" if integer else "number"
        raise ValueError(f"{name} must be a positive {kind}, got {value!r}")


def cbaa(bids: torch.Tensor, adjacency: torch.Tensor, rounds: int) -> tuple[torch.Tensor, int]:
    """Run at most ``rounds`` synchronous CBAA rounds on a batch of auctions.

    ``bids [E, N, A]``: agent i's bid on task column a (``-inf``: does not bid); a bid of
    :data:`KEEP_BID` or more marks a task the agent already holds and never gives up.
    ``adjacency [E, N, N]`` bool: who hears whom (made symmetric and reflexive here).
    Returns ``(held [E, N], rounds_run)``: the column each agent believes it wins after the
    last round (-1 none), and the number of rounds run (fewer once nothing can change).
    """
    if bids.ndim != 3 or adjacency.shape != (bids.shape[0], bids.shape[1], bids.shape[1]):
        raise ValueError(
            f"bids must be [E, N, A] and adjacency [E, N, N], got {list(bids.shape)} "
            f"and {list(adjacency.shape)}"
        )
    e, n, a = bids.shape
    held = torch.full((e, n), -1, dtype=torch.long)  # [E, N]
    # only the columns someone bids on matter: compact them to the left, per env
    relevant = torch.isfinite(bids).any(1)  # [E, A]
    width = int(relevant.sum(1).max()) if a else 0
    if width == 0 or n == 0:
        return held, 0
    if width < a:
        packed_cols = torch.argsort((~relevant).to(torch.int8), dim=1, stable=True)[:, :width]
        packed, used = cbaa(
            bids.gather(2, packed_cols.unsqueeze(1).expand(e, n, width)), adjacency, rounds
        )  # [E, N]
        full = packed_cols.gather(1, packed.clamp(min=0))  # [E, N]
        return torch.where(packed >= 0, full, -1), used
    eye = torch.eye(n, dtype=torch.bool)
    adj = adjacency | adjacency.transpose(1, 2) | eye  # [E, N, N]
    # rank[e, i, a]: place of agent i's bid on task a, by bid (descending) then agent index
    order = torch.argsort(-bids, dim=1, stable=True)  # [E, N, A]
    rank = torch.empty_like(order)
    rank.scatter_(1, order, torch.arange(n).view(1, n, 1).expand(e, n, a))
    rank = rank.to(torch.int16 if n < 32000 else torch.int32)  # [E, N, A]
    none = torch.iinfo(rank.dtype).max  # no bid known
    can_bid = torch.isfinite(bids)  # [E, N, A]
    keep = bids >= KEEP_BID  # [E, N, A]
    belief = torch.where(keep, rank, none)  # [E, N, A] best rank agent i knows, per task
    held = torch.where(keep.any(-1), keep.to(torch.int8).argmax(-1), -1)  # [E, N]
    masked_bids = torch.where(can_bid, bids, -torch.inf)  # [E, N, A]
    rows = torch.arange(e).view(e, 1).expand(e, n)  # [E, N]
    cols = torch.arange(n).view(1, n).expand(e, n)  # [E, N]
    done, changed = 0, True  # at least one consensus, so shared held tasks resolve
    for _ in range(rounds):
        # 1. auction: agents holding nothing bid on their best task they can still win
        beats = can_bid & (rank < belief) & (held < 0).unsqueeze(-1)  # [E, N, A]
        bidding = beats.any(-1)  # [E, N]
        if not changed and not bool(bidding.any()):
            break  # nobody bids and the last consensus changed nothing: converged
        best = torch.where(beats, masked_bids, -torch.inf).argmax(-1)  # [E, N]
        held = torch.where(bidding, best, held)
        own = rank.gather(2, best.unsqueeze(-1)).squeeze(-1)  # [E, N]
        current = belief[rows, cols, best]  # [E, N]
        belief[rows, cols, best] = torch.where(bidding, own, current)
        # 2. consensus: best (lowest) rank over the neighbours, per task
        heard = torch.where(adj.unsqueeze(-1), belief.unsqueeze(1), none)  # [E, N, N, A]
        agreed = heard.amin(2)  # [E, N, A]
        changed = not torch.equal(agreed, belief)
        belief = agreed
        mine = belief.gather(2, held.clamp(min=0).unsqueeze(-1)).squeeze(-1)  # [E, N]
        mine_rank = rank.gather(2, held.clamp(min=0).unsqueeze(-1)).squeeze(-1)  # [E, N]
        held = torch.where((held >= 0) & (mine != mine_rank), -1, held)  # outbid: drop
        done += 1
    return held, done


class CBBAPolicy(Policy):
    """CBAA (CBBA with bundle length 1) over local observations and a comm graph.

    Options: ``comm_radius`` (m, default 2 R_obs): agents at most this far apart exchange
    bids each round; ``rounds`` (default 10): the most consensus rounds per decision
    step; ``bundle_length`` (default 1): only 1 is implemented. See the module docstring
    for the bid, who bids and why conflicts can remain.
    """

    name = "cbba"
    cost = 5.0
    mode = "local"
    description = "CBAA: local auctions, max-consensus over agents within 2 R_obs"

    def __init__(
        self,
        config: ScenarioConfig,
        comm_radius: float | None = None,
        rounds: int = 10,
        bundle_length: int = 1,
    ) -> None:
        super().__init__(config)
        if comm_radius is None:
            comm_radius = 2.0 * config.obs_radius
        _check_positive("comm_radius", comm_radius, integer=False)
        _check_positive("rounds", rounds, integer=True)
        _check_positive("bundle_length", bundle_length, integer=True)
        if bundle_length != 1:
            raise ValueError(
                f"bundle_length must be 1 (CBAA; longer bundles are not implemented), "
                f"got {bundle_length}"
            )
        self.comm_radius = float(comm_radius)
        self.rounds = rounds
        self.bundle_length = bundle_length
        self.rounds_run: list[int] = []  # rounds used at each call of act (diagnostic)

    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None:
        self.rounds_run = []

    def bids(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-agent bids over the global task columns, from local information only.

        Returns ``(bids [E, N, A], column [E, N, K])``: the bid of each agent on each column
        of ``obs["global_tasks"]`` (``-inf`` where it does not bid) and the column of each
        observed slot (-1 in padding).
        """
        cfg = self.cfg
        task_id, task_mask = obs["task_id"], obs["task_mask"]  # [E, N, K]
        gid = obs["global_task_id"]  # [E, A]
        e, n, k = task_id.shape
        a = gid.shape[1]
        # column of each observed slot: look its episode-unique id up in the global list
        width = int(max(int(gid.max()) if gid.numel() else -1, int(task_id.max()) if k else -1))
        lut = torch.full((e, width + 2), -1, dtype=torch.long)  # [E, ids + 1]
        lut.scatter_(1, gid + 1, torch.arange(a).expand(e, a).contiguous())
        lut[:, 0] = -1  # id -1 (padding)
        column = lut.gather(1, (task_id + 1).reshape(e, n * k)).reshape(e, n, k)  # [E, N, K]
        column = torch.where(task_mask, column, -1)
        # eq. 12 distance and eq. 11 tau_rem, as the agent observes them
        dist = obs["edges"][..., 2] * cfg.obs_radius  # [E, N, K] m
        time_scale = max(cfg.deadline_max, cfg.service_max)
        remaining = obs["tasks"][..., 3] * time_scale  # [E, N, K] s
        arrival = travel_time(dist, cfg.v_max, cfg.a_max)  # [E, N, K] s
        bidder = obs["free"].clone()  # [E, N]
        if cfg.ground_when_empty:
            bidder &= obs["agent"][..., 5] > 0
        ok = task_mask & (column >= 0) & (arrival <= remaining) & bidder.unsqueeze(-1)
        slot_bid = torch.where(ok, -arrival, -torch.inf)  # [E, N, K]
        bids = torch.full((e, n, a + 1), -torch.inf)  # [E, N, A + 1]; column A: sink
        bids.scatter_(2, torch.where(ok, column, a), slot_bid)
        # travelling agents hold their target with priority
        target = obs["global_target"]  # [E, N]
        travelling = (target >= 0) & ~obs["in_service"] & ~obs["free"]  # [E, N]
        keep_col = torch.where(travelling, target, a).unsqueeze(-1)  # [E, N, 1]
        bids.scatter_(2, keep_col, torch.full_like(keep_col, KEEP_BID, dtype=bids.dtype))
        return bids[..., :a], column

    def adjacency(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[E, N, N]`` bool: agents within ``comm_radius`` of each other (self included)."""
        pos = obs["agent"][..., :2] * self.cfg.world_size  # [E, N, 2] m
        return torch.cdist(pos, pos) <= self.comm_radius  # [E, N, N]

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        task_mask = obs["task_mask"]  # [E, N, K]
        actions = torch.zeros(task_mask.shape[:2], dtype=torch.long)  # [E, N]
        if task_mask.shape[-1] == 0 or not bool(task_mask.any()):
            return actions
        bids, column = self.bids(obs)
        held, used = cbaa(bids, self.adjacency(obs), self.rounds)  # [E, N]
        self.rounds_run.append(used)
        match = (column == held.unsqueeze(-1)) & (held >= 0).unsqueeze(-1)  # [E, N, K]
        won = match.any(-1) & obs["free"]  # [E, N]
        return torch.where(won, match.to(torch.int8).argmax(-1) + 1, actions)

"""GD (paper section 4.2): each free agent takes the nearest task it observes."""

from __future__ import annotations

import torch

from stagrl.policies.base import Policy


class GreedyPolicy(Policy):
    """Nearest observed task, no coordination (conflicts allowed and counted in ACR).

    Observed tasks are ordered nearest first, so the nearest is slot 1 when any is seen;
    committed agents' actions are ignored by the env.
    """

    name = "greedy"
    mode = "local"
    description = "GD: nearest observed task, no coordination"

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        mask = obs["task_mask"]  # [E, N, K]
        if mask.shape[-1] == 0:
            return torch.zeros(mask.shape[:2], dtype=torch.long)
        return mask[..., 0].long()  # [E, N]


class GreedyIntentPolicy(Policy):
    """Greedy that listens to its neighbours (ours): the nearest observed task that no
    heard neighbour nearer to it is flying to and no heard free neighbour is nearer to
    (``obs["claims"]``, docs/scenario.md); idle when every observed task is so taken.
    A one-round "nearest agent wins" auction: conflicts remain only between agents out of
    each other's range or deciding in the same step for tasks the rule does not separate.

    The same information the STGGA actor gets, used by a fixed rule: the decentralised
    heuristic a learner with neighbour intent has to beat."""

    name = "greedy-intent"
    mode = "local"
    description = "GD + neighbour intent: nearest task no nearer neighbour takes"

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        mask = obs["task_mask"]  # [E, N, K]
        if mask.shape[-1] == 0:
            return torch.zeros(mask.shape[:2], dtype=torch.long)
        claims = obs["claims"]  # [E, N, K, 3] = [claimed, lead, nearer_free]
        lost = (claims[..., 0] > 0) & (claims[..., 1] > 0)  # a claimant is nearer
        lost |= claims[..., 2] > 0  # or a free neighbour is nearer: leave it to them
        ok = mask & ~lost
        first = ok.long().argmax(-1)  # nearest first: the first allowed slot
        return torch.where(ok.any(-1), first + 1, 0)  # [E, N]

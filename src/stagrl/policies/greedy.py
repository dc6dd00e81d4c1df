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

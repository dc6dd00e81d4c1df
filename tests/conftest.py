import pytest
import torch

from stagrl import ScenarioConfig


@pytest.fixture(autouse=True)
def _single_thread():
    torch.set_num_threads(1)


def random_actions(obs: dict, gen: torch.Generator) -> torch.Tensor:
    """Uniform over each agent's valid local actions 0..K_i."""
    count = obs["task_mask"].sum(-1)  # [E, N]
    u = torch.rand(count.shape, generator=gen)
    return torch.floor(u * (count + 1).float()).long().clamp(max=count)


def greedy_actions(obs: dict) -> torch.Tensor:
    mask = obs["task_mask"]
    if mask.shape[-1] == 0:
        return torch.zeros(mask.shape[:2], dtype=torch.long)
    return mask[..., 0].long()


SMALL = ScenarioConfig(num_agents=6, arrival_rate=0.3, horizon=120)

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


def roll_actor(net, env, steps: int, act) -> None:
    """Steps ``env`` ``steps`` times from a reset with the actor ``net`` read (no grad) at
    each step: ``act(obs, logits)`` checks what it needs and returns the actions to take."""
    obs = env.reset()
    state = net.initial_state(env.num_envs, env.cfg.num_agents)
    for _ in range(steps):
        with torch.no_grad():
            logits, state, _ = net(obs, state)
        obs, *_ = env.step(act(obs, logits))


def chosen_slot(obs: dict, key: str, action: torch.Tensor) -> torch.Tensor:
    """``[E, N]`` ``obs[key]`` (a per-slot bool) at each agent's action, False for idle."""
    slot = (action - 1).clamp(min=0).unsqueeze(-1)
    return obs[key].gather(-1, slot).squeeze(-1) & (action > 0)

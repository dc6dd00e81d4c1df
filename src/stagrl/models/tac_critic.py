"""Topology-aware critic (TAC): a GCN on the global agent-task graph with conflicts (eq. 22-24).

Nodes are the N agents and the A open tasks of ``obs["global_tasks"]``. Inputs (the
``SwarmEnv`` observation, see ``stagrl.env.swarm_env``):

======================  ================  =============================================
key                     shape             use
======================  ================  =============================================
``agent``               [B, N, 6]  f32    agent node features (positions / world size)
``in_service``          [B, N] bool       agent node feature
``global_tasks``        [B, A, 6]  f32    task node features (eq. 11 + [in_service])
``global_task_mask``    [B, A] bool       real task node (padding changes no output)
``global_target``       [B, N] long       column of ``global_tasks`` targeted (-1 none)
``service_left``        [B, N]  f32       with ``choice``: service time left (scaled)
``time``                [B]     f32       with ``time_to_go``: simulation time t (s)
======================  ================  =============================================

Output: per-agent values V_i [B, N]. Design choices are in docs/models-notes.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stagrl.config import ScenarioConfig
from stagrl.env.observation import AGENT_FEATURES, GLOBAL_TASK_FEATURES
from stagrl.utils import (
    ConfigBase,
    check_global_obs,
    doc_field,
    is_num,
)

AGENT_NODE_FEATURES = AGENT_FEATURES + 2  # s_i^a + [has_target, in_service]
# with CriticConfig.choice (ours): the agent's target task's eq. 11 features, its distance
# to it / R_obs and the service time it has left
CHOICE_FEATURES = GLOBAL_TASK_FEATURES + 2


@dataclass(frozen=True)
class CriticConfig(ConfigBase):
    """Hyper-parameters and ablation switches of :class:`TopologyAwareCritic`."""

    hidden: int = doc_field("node embedding / GCN width", default=64)
    layers: int = doc_field("GCN layers (eq. 24)", default=2)
    beta: float = doc_field(
        "conflict weight beta (eq. 23); 0 = the standard GCN critic ablation", default=1.0
    )
    sigma_c: float = doc_field(
        "conflict length scale sigma_c (eq. 22), metres, on the two agents' distance",
        default=400.0,
    )
    global_pool: bool = doc_field(
        "append a masked mean-pool of all nodes to each agent's value input", default=True
    )
    choice: bool = doc_field(
        "agent nodes also carry their target task's features, distance and service time "
        "left, so V_i sees the agent's choice (ours; off = the paper's critic)",
        default=False,
    )
    time_to_go: bool = doc_field(
        "agent nodes also carry the time left in the episode, (T - t) / T (ours)",
        default=False,
    )

    def __post_init__(self) -> None:
        need = self.need
        self.need_positive_ints("hidden", "layers")
        need(
            is_num(self.beta) and self.beta >= 0,
            f"beta must be a finite number >= 0, got {self.beta!r}",
        )
        need(
            is_num(self.sigma_c) and self.sigma_c > 0,
            f"sigma_c must be a finite number > 0, got {self.sigma_c!r}",
        )
        self.need_bools("global_pool", "choice", "time_to_go")


class TopologyAwareCritic(nn.Module):
    """Centralised per-agent value V_i(S_t) (paper section 3.4). See the module docstring."""

    def __init__(
        self, config: CriticConfig | None = None, scenario: ScenarioConfig | None = None
    ) -> None:
        super().__init__()
        cfg = config if config is not None else CriticConfig()
        scn = scenario if scenario is not None else ScenarioConfig()
        if not isinstance(cfg, CriticConfig):
            raise ValueError(f"config must be a CriticConfig, got {type(cfg).__name__}")
        if not isinstance(scn, ScenarioConfig):
            raise ValueError(f"scenario must be a ScenarioConfig, got {type(scn).__name__}")
        self.cfg = cfg
        self.world_size = float(scn.world_size)
        self.obs_radius = float(scn.obs_radius)
        self.episode_s = float(scn.horizon * scn.dt)
        d = cfg.hidden
        # separate input projections put both node types in one width
        width = AGENT_NODE_FEATURES + CHOICE_FEATURES * cfg.choice + int(cfg.time_to_go)
        self.agent_in = nn.Linear(width, d)
        self.task_in = nn.Linear(GLOBAL_TASK_FEATURES, d)
        self.gcn = nn.ModuleList(nn.Linear(d, d, bias=False) for _ in range(cfg.layers))
        head_in = 2 * d if cfg.global_pool else d
        self.head = nn.Sequential(nn.Linear(head_in, d), nn.ReLU(), nn.Linear(d, 1))

    def adjacency(self, obs: dict[str, Tensor]) -> Tensor:
        """Enhanced adjacency A + beta [C 0; 0 0] over [agents; tasks]: ``[B, N+A, N+A]``
        (no self-loops; padded task nodes have empty rows and columns)."""
        agent, tasks = obs["agent"], obs["global_tasks"]
        tmask, target = obs["global_task_mask"], obs["global_target"]
        b, n, _ = agent.shape
        a = tasks.shape[1]
        apos = agent[..., :2] * self.world_size  # [B, N, 2] metres
        tpos = tasks[..., :2] * self.world_size  # [B, A, 2] metres
        # base bipartite adjacency: task within R_obs of the agent, or the agent's target
        d2 = ((apos.unsqueeze(2) - tpos.unsqueeze(1)) ** 2).sum(-1)  # [B, N, A]
        near = d2 <= self.obs_radius**2
        cols = torch.arange(a, device=agent.device)
        aimed = target.unsqueeze(-1) == cols  # [B, N, A]
        a_at = ((near | aimed) & tmask.unsqueeze(1)).to(agent.dtype)  # [B, N, A]

        # eq. 22: agents p != q with the same target; decay on the agents' distance
        same = (target.unsqueeze(2) == target.unsqueeze(1)) & (target >= 0).unsqueeze(2)
        same &= ~torch.eye(n, dtype=torch.bool, device=agent.device)  # [B, N, N]
        dd2 = ((apos.unsqueeze(2) - apos.unsqueeze(1)) ** 2).sum(-1)  # [B, N, N]
        conflict = same.to(agent.dtype) * torch.exp(-dd2 / (2 * self.cfg.sigma_c**2))

        # eq. 23: symmetric block matrix
        top = torch.cat([self.cfg.beta * conflict, a_at], -1)  # [B, N, N+A]
        bottom = torch.cat([a_at.transpose(1, 2), agent.new_zeros(b, a, a)], -1)  # [B, A, N+A]
        return torch.cat([top, bottom], 1)  # [B, N+A, N+A]

    def choice_features(self, obs: dict[str, Tensor]) -> Tensor:
        """``[B, N, CHOICE_FEATURES]``: each agent's target task's features (zeros without a
        target), its distance to it / R_obs and its service time left (ours)."""
        agent, tasks, target = obs["agent"], obs["global_tasks"], obs["global_target"]
        has = (target >= 0).unsqueeze(-1)  # [B, N, 1]
        col = target.clamp_min(0).unsqueeze(-1)  # [B, N, 1]
        if tasks.shape[1]:
            chosen = tasks.gather(1, col.expand(-1, -1, tasks.shape[-1]))  # [B, N, F]
        else:
            chosen = tasks.new_zeros(*target.shape, tasks.shape[-1])
        chosen = chosen * has
        apos = agent[..., :2] * self.world_size  # [B, N, 2] metres
        dist = torch.linalg.vector_norm(apos - chosen[..., :2] * self.world_size, dim=-1)
        dist = dist.unsqueeze(-1) * has / self.obs_radius  # [B, N, 1]
        left = obs["service_left"].to(agent.dtype).unsqueeze(-1)  # [B, N, 1]
        return torch.cat([chosen, dist, left], -1)

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        """Per-agent values ``[B, N]``."""
        agent = obs["agent"]
        b, n, a = check_global_obs(obs, AGENT_FEATURES, GLOBAL_TASK_FEATURES)
        tasks = obs["global_tasks"]
        tmask = obs["global_task_mask"].bool()
        target = obs["global_target"]
        target = torch.where((target >= 0) & (target < a), target, -1)
        obs = {**obs, "global_target": target, "global_task_mask": tmask}

        # node features, projected to a common width
        has_target = (target >= 0).to(agent.dtype).unsqueeze(-1)
        busy = obs["in_service"].to(agent.dtype).unsqueeze(-1)
        parts = [agent, has_target, busy]
        if self.cfg.choice:
            parts.append(self.choice_features(obs))
        if self.cfg.time_to_go:
            left = 1.0 - obs["time"].to(agent.dtype) / self.episode_s  # [B]
            parts.append(left.view(b, 1, 1).expand(b, n, 1))
        x_agent = self.agent_in(torch.cat(parts, -1))  # [B, N, d]
        x_task = self.task_in(tasks.masked_fill(~tmask.unsqueeze(-1), 0.0))  # [B, A, d]
        h = torch.cat([x_agent, x_task], 1)  # [B, N+A, d]

        # eq. 24: symmetric normalisation of (A_hat + I)
        adj = self.adjacency(obs) + torch.eye(n + a, dtype=agent.dtype, device=agent.device)
        dinv = adj.sum(-1).rsqrt()  # [B, N+A]; >= 1 from the self-loop
        norm = dinv.unsqueeze(-1) * adj * dinv.unsqueeze(-2)  # [B, N+A, N+A]
        for layer in self.gcn:
            h = torch.relu(torch.bmm(norm, layer(h)))  # [B, N+A, d]

        # per-agent value from the agent nodes (+ masked mean-pool of all real nodes)
        h_agent = h[:, :n]  # [B, N, d]
        if self.cfg.global_pool:
            node_mask = torch.cat([tmask.new_ones(b, n), tmask], 1).unsqueeze(-1)  # [B, N+A, 1]
            pooled = (h * node_mask).sum(1) / node_mask.sum(1)  # [B, d]
            h_agent = torch.cat([h_agent, pooled.unsqueeze(1).expand(b, n, -1)], -1)
        return self.head(h_agent).squeeze(-1)  # [B, N]


def make_critic(
    config: CriticConfig | None = None, scenario: ScenarioConfig | None = None
) -> TopologyAwareCritic:
    """Factory for trainers; ``scenario`` gives ``world_size`` and ``obs_radius``."""
    return TopologyAwareCritic(config if config is not None else CriticConfig(), scenario)

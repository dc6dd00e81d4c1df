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
======================  ================  =============================================

Output: per-agent values V_i [B, N]. Design choices are in docs/models-notes.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from torch import Tensor, nn

from stagrl.config import ScenarioConfig
from stagrl.env.observation import AGENT_FEATURES, GLOBAL_TASK_FEATURES

AGENT_NODE_FEATURES = AGENT_FEATURES + 2  # s_i^a + [has_target, in_service]


def _doc(text: str, **kw: Any) -> Any:
    return field(metadata={"doc": text}, **kw)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


@dataclass(frozen=True)
class CriticConfig:
    """Hyper-parameters and ablation switches of :class:`TopologyAwareCritic`."""

    hidden: int = _doc("node embedding / GCN width", default=64)
    layers: int = _doc("GCN layers (eq. 24)", default=2)
    beta: float = _doc(
        "conflict weight beta (eq. 23); 0 = the standard GCN critic ablation", default=1.0
    )
    sigma_c: float = _doc(
        "conflict length scale sigma_c (eq. 22), metres, on the two agents' distance",
        default=400.0,
    )
    global_pool: bool = _doc(
        "append a masked mean-pool of all nodes to each agent's value input", default=True
    )

    def __post_init__(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"invalid CriticConfig: {msg}")

        for name in ("hidden", "layers"):
            value = getattr(self, name)
            need(_is_int(value) and value > 0, f"{name} must be a positive integer, got {value!r}")
        need(
            _is_num(self.beta) and self.beta >= 0,
            f"beta must be a finite number >= 0, got {self.beta!r}",
        )
        need(
            _is_num(self.sigma_c) and self.sigma_c > 0,
            f"sigma_c must be a finite number > 0, got {self.sigma_c!r}",
        )
        need(
            isinstance(self.global_pool, bool),
            f"global_pool must be a bool, got {self.global_pool!r}",
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CriticConfig:
        """Build from a mapping; unknown keys are a ``ValueError``."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"invalid CriticConfig: unknown field(s) {unknown}; known: {known}")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _check_shape(name: str, tensor: Tensor, expected: tuple[int, ...]) -> None:
    if tuple(tensor.shape) != expected:
        raise ValueError(f"{name}: expected shape {list(expected)}, got {list(tensor.shape)}")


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
        d = cfg.hidden
        # separate input projections put both node types in one width
        self.agent_in = nn.Linear(AGENT_NODE_FEATURES, d)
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

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        """Per-agent values ``[B, N]``."""
        agent = obs["agent"]
        if agent.dim() != 3 or agent.shape[-1] != AGENT_FEATURES:
            raise ValueError(
                f"obs['agent']: expected shape [B, N, {AGENT_FEATURES}], got {list(agent.shape)}"
            )
        b, n, _ = agent.shape
        tasks = obs["global_tasks"]
        a = tasks.shape[1] if tasks.dim() == 3 else -1
        _check_shape("obs['global_tasks']", tasks, (b, a, GLOBAL_TASK_FEATURES))
        _check_shape("obs['global_task_mask']", obs["global_task_mask"], (b, a))
        _check_shape("obs['global_target']", obs["global_target"], (b, n))
        _check_shape("obs['in_service']", obs["in_service"], (b, n))
        tmask = obs["global_task_mask"].bool()
        target = obs["global_target"]
        target = torch.where((target >= 0) & (target < a), target, -1)
        obs = {**obs, "global_target": target, "global_task_mask": tmask}

        # node features, projected to a common width
        has_target = (target >= 0).to(agent.dtype).unsqueeze(-1)
        busy = obs["in_service"].to(agent.dtype).unsqueeze(-1)
        x_agent = self.agent_in(torch.cat([agent, has_target, busy], -1))  # [B, N, d]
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

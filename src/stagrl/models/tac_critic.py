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
``propagation``         [B, N+A, N+A]     optional: ``propagation(obs)``, precomputed
``propagation_index``   [3, nnz] long     optional, with ``propagation_values`` [2, nnz]:
                                          its nonzeros (``propagation_entries``)
======================  ================  =============================================

Output: per-agent values V_i [B, N]. Design choices are in docs/models-notes.md.

Two forwards compute the same values (within float reassociation, ``tests/test_models.py``):
the sparse one (``TopologyAwareCritic.sparse = True``, the default) passes messages over the
nonzeros of the propagation matrix only (a block-diagonal CSR product over the batch's
graphs; a few entries per node where the dense product has N+A), folds the input
projections into the first GCN layer and applies the head's mean-pool half once per graph;
the dense one (``sparse = False``) is eq. 24 as written, ``torch.bmm`` of the [N+A, N+A]
matrix. Both read the same parameters, so checkpoints load into either.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stagrl.config import ScenarioConfig
from stagrl.env.observation import AGENT_FEATURES, GLOBAL_TASK_FEATURES
from stagrl.utils import (
    ConfigBase,
    check_global_obs,
    check_shape,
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


class _BlockSpMM(torch.autograd.Function):
    """``s @ y`` for a sparse CSR ``s`` [V, V] and a dense ``y`` [V, d]; the gradient is
    ``s^T @ g`` (``st``, given in CSR too), itself differentiable, so that the eq. 30
    gradient penalty (``create_graph``) can be minimised through it."""

    @staticmethod
    def forward(ctx, s: Tensor, st: Tensor, y: Tensor) -> Tensor:  # type: ignore[override]
        ctx.s, ctx.st = s, st
        return s @ y

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[None, None, Tensor]:  # type: ignore[override]
        return None, None, _BlockSpMM.apply(ctx.st, ctx.s, grad.contiguous())


def propagation_entries(norm: Tensor) -> tuple[Tensor, Tensor]:
    """The nonzeros of the propagation matrices ``norm`` [B, W, W] (eq. 24): ``index``
    [3, nnz] long (graph b, row, column; in row-major order) and ``values`` [2, nnz]
    (``norm[b, row, col]`` and, for the gradient, ``norm[b, col, row]``). The pattern is
    made symmetric (the matrix of eq. 24 is), so both value rows share it."""
    pattern = norm != 0
    pattern = pattern | pattern.transpose(1, 2)  # [B, W, W]
    gb, row, col = pattern.nonzero(as_tuple=True)  # [nnz] each
    return torch.stack([gb, row, col]), torch.stack([norm[gb, row, col], norm[gb, col, row]])


def block_csr(index: Tensor, values: Tensor, b: int, w: int) -> tuple[Tensor, Tensor]:
    """One block-diagonal sparse CSR matrix [B W, B W] over the nodes ``b * W + k`` from
    :func:`propagation_entries` (sorted by graph, then row, then column), and its
    transpose. 32-bit indices: the CPU's fast sparse product needs them."""
    gb, row, col = index
    dst = gb * w + row  # [nnz], sorted
    crow = torch.zeros(b * w + 1, dtype=torch.int32, device=index.device)
    crow[1:] = torch.bincount(dst, minlength=b * w).cumsum(0)
    src = (gb * w + col).to(torch.int32)  # [nnz]
    size = (b * w, b * w)
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        s = torch.sparse_csr_tensor(crow, src, values[0], size, check_invariants=False)
        st = torch.sparse_csr_tensor(crow, src, values[1], size, check_invariants=False)
    return s, st


def dense_propagation(index: Tensor, values: Tensor, b: int, w: int) -> Tensor:
    """The propagation matrices [B, W, W] of :func:`propagation_entries` (padded task nodes
    without entries get 1 on the diagonal, as :meth:`TopologyAwareCritic.propagation`)."""
    norm = values.new_zeros(b, w, w)
    norm.diagonal(dim1=1, dim2=2).fill_(1.0)
    norm[index[0], index[1], index[2]] = values[0]
    return norm


class TopologyAwareCritic(nn.Module):
    """Centralised per-agent value V_i(S_t) (paper section 3.4). See the module docstring.
    ``sparse`` (attribute, default True) picks the forward; both give the same values."""

    def __init__(
        self,
        config: CriticConfig | None = None,
        scenario: ScenarioConfig | None = None,
        sparse: bool = True,
    ) -> None:
        super().__init__()
        self.sparse = bool(sparse)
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

    def _clean(self, obs: dict[str, Tensor]) -> tuple[dict[str, Tensor], int, int, int]:
        """``obs`` with bool task mask and targets outside the A columns as -1; ``(B, N, A)``."""
        b, n, a = check_global_obs(obs, AGENT_FEATURES, GLOBAL_TASK_FEATURES)
        target = obs["global_target"]
        target = torch.where((target >= 0) & (target < a), target, -1)
        tmask = obs["global_task_mask"].bool()
        return {**obs, "global_target": target, "global_task_mask": tmask}, b, n, a

    def propagation(self, obs: dict[str, Tensor]) -> Tensor:
        """The GCN's propagation matrix D^-1/2 (A_hat + I) D^-1/2 (eq. 24; A_hat of eq.
        22-23 as in :meth:`adjacency`): ``[B, N+A, N+A]``. Parameter-free, a function of the
        observation only (``obs["propagation"]`` passes a precomputed one to :meth:`forward`).
        Written block by block into one zero matrix; each entry does not depend on the
        padding width A (padded task nodes: 1 on the diagonal, 0 elsewhere)."""
        obs, b, n, a = self._clean(obs)
        agent, tasks = obs["agent"], obs["global_tasks"]
        tmask, target = obs["global_task_mask"], obs["global_target"]
        apos = agent[..., :2] * self.world_size  # [B, N, 2] metres
        tpos = tasks[..., :2] * self.world_size  # [B, A, 2] metres
        # base bipartite adjacency: task within R_obs of the agent, or the agent's target
        d2 = ((apos.unsqueeze(2) - tpos.unsqueeze(1)) ** 2).sum(-1)  # [B, N, A]
        aimed = target.unsqueeze(-1) == torch.arange(a, device=agent.device)  # [B, N, A]
        a_at = ((d2 <= self.obs_radius**2) | aimed) & tmask.unsqueeze(1)  # [B, N, A]
        a_at = a_at.to(agent.dtype)
        # eq. 22: agents p != q with the same target; decay on the agents' distance
        same = (target.unsqueeze(2) == target.unsqueeze(1)) & (target >= 0).unsqueeze(2)
        same &= ~torch.eye(n, dtype=torch.bool, device=agent.device)  # [B, N, N]
        dd2 = ((apos.unsqueeze(2) - apos.unsqueeze(1)) ** 2).sum(-1)  # [B, N, N]
        conflict = self.cfg.beta * (
            same.to(agent.dtype) * torch.exp(-dd2 / (2 * self.cfg.sigma_c**2))
        )
        # eq. 24: degrees of A_hat + I (the 0/1 agent-task block sums exactly in any order)
        deg = torch.cat([conflict.sum(-1) + a_at.sum(-1), a_at.sum(1)], 1) + 1.0  # [B, N+A]
        dinv = deg.rsqrt()  # [B, N+A]; >= 1 from the self-loop
        da, dt = dinv[:, :n], dinv[:, n:]
        # eq. 23 blocks [beta C, A_at; A_at^T, 0] + I, each scaled as D^-1/2 . D^-1/2
        out = agent.new_zeros(b, n + a, n + a)
        out[:, :n, :n] = da.unsqueeze(-1) * conflict * da.unsqueeze(-2)
        at = da.unsqueeze(-1) * a_at * dt.unsqueeze(-2)  # [B, N, A]
        out[:, :n, n:] = at
        out[:, n:, :n] = dt.unsqueeze(-1) * a_at.transpose(1, 2) * da.unsqueeze(-2)
        out.diagonal(dim1=1, dim2=2).copy_(dinv * dinv)
        return out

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

    def node_features(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Agent node inputs ``[B, N, width]`` and task node inputs ``[B, A, 6]`` (padded
        task nodes zero) of a cleaned observation (:meth:`_clean`)."""
        agent, tasks = obs["agent"], obs["global_tasks"]
        tmask, target = obs["global_task_mask"], obs["global_target"]
        b, n = agent.shape[:2]
        has_target = (target >= 0).to(agent.dtype).unsqueeze(-1)
        busy = obs["in_service"].to(agent.dtype).unsqueeze(-1)
        parts = [agent, has_target, busy]
        if self.cfg.choice:
            parts.append(self.choice_features(obs))
        if self.cfg.time_to_go:
            left = 1.0 - obs["time"].to(agent.dtype) / self.episode_s  # [B]
            parts.append(left.view(b, 1, 1).expand(b, n, 1))
        return torch.cat(parts, -1), tasks.masked_fill(~tmask.unsqueeze(-1), 0.0)

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        """Per-agent values ``[B, N]``. The propagation matrix of the same observation may
        come precomputed (not rebuilt): ``obs["propagation"]`` (:meth:`propagation`) or
        its nonzeros ``obs["propagation_index"]`` and ``obs["propagation_values"]``
        (:func:`propagation_entries`, where entries of padded task nodes may be left out)."""
        return self.values_at(obs, None)

    def values_at(self, obs: dict[str, Tensor], rows: Tensor | None) -> Tensor:
        """``forward(obs)[rows]`` (``rows`` [B, N] bool; None: all, ``[B, N]``), with the
        value head run on those agents only."""
        norm = obs.get("propagation")
        entries = (obs.get("propagation_index"), obs.get("propagation_values"))
        obs, b, n, a = self._clean(obs)
        w = n + a
        if entries[0] is not None and entries[1] is not None:
            index, values = entries
            check_shape("obs['propagation_values']", values, (2, index.shape[-1]))
            if index.dim() != 2 or index.shape[0] != 3:
                raise ValueError(
                    f"obs['propagation_index']: expected shape [3, nnz], got {list(index.shape)}"
                )
            if index.numel() and (int(index[0].max()) >= b or int(index[1:].max()) >= w):
                raise ValueError(f"obs['propagation_index'] points outside {b} graphs of {w} nodes")
            norm = None if self.sparse else dense_propagation(index, values, b, w)
        else:
            if norm is None:
                norm = self.propagation(obs)
            else:
                check_shape("obs['propagation']", norm, (b, w, w))
            if self.sparse:
                index, values = propagation_entries(norm)
        x_agent, x_task = self.node_features(obs)  # [B, N, width], [B, A, 6]
        node_mask = torch.cat([obs["global_task_mask"].new_ones(b, n), obs["global_task_mask"]], 1)
        if rows is not None:
            check_shape("rows", rows, (b, n))
        if self.sparse:
            s, st = block_csr(index, values, b, w)
            return self._sparse_values(x_agent, x_task, (s, st), node_mask.unsqueeze(-1), rows)
        out = self._dense_values(x_agent, x_task, norm, node_mask.unsqueeze(-1))
        return out if rows is None else out[rows]

    def _dense_values(
        self, x_agent: Tensor, x_task: Tensor, norm: Tensor, node_mask: Tensor
    ) -> Tensor:
        """Eq. 24 as written: node projections, then ``relu(norm @ (H W))`` per layer."""
        n = x_agent.shape[1]
        h = torch.cat([self.agent_in(x_agent), self.task_in(x_task)], 1)  # [B, N+A, d]
        for layer in self.gcn:
            h = torch.relu(torch.bmm(norm, layer(h)))  # [B, N+A, d]
        # per-agent value from the agent nodes (+ masked mean-pool of all real nodes)
        h_agent = h[:, :n]  # [B, N, d]
        if self.cfg.global_pool:
            pooled = (h * node_mask).sum(1) / node_mask.sum(1)  # [B, d]
            h_agent = torch.cat([h_agent, pooled.unsqueeze(1).expand_as(h_agent)], -1)
        return self.head(h_agent).squeeze(-1)  # [B, N]

    def _sparse_values(
        self,
        x_agent: Tensor,
        x_task: Tensor,
        csr: tuple[Tensor, Tensor],
        node_mask: Tensor,
        rows: Tensor | None,
    ) -> Tensor:
        """:meth:`_dense_values` reorganised, the same maths: the products run over the
        nonzeros of ``norm`` only, the input projections fold into the first GCN layer
        (W_1 (W_in x + b) = (W_1 W_in) x + W_1 b), the head's first layer applies its
        mean-pool columns once per graph, and the head runs on ``rows`` only."""
        b, n, _ = x_agent.shape
        w = node_mask.shape[1]
        s, st = csr  # [B W, B W] block-diagonal

        def propagate(y: Tensor) -> Tensor:  # eq. 24: relu(D^-1/2 (A_hat + I) D^-1/2 Y)
            out = _BlockSpMM.apply(s, st, y.reshape(b * w, -1).contiguous())  # [B W, d]
            return torch.relu(out).view(b, w, -1)  # [B, N+A, d]

        first = self.gcn[0].weight  # [d, d]
        y = torch.cat(
            [
                F.linear(x_agent, first @ self.agent_in.weight, first @ self.agent_in.bias),
                F.linear(x_task, first @ self.task_in.weight, first @ self.task_in.bias),
            ],
            1,
        )  # [B, N+A, d] = gcn[0](cat(agent_in(x_agent), task_in(x_task)))
        h = propagate(y)
        for layer in self.gcn[1:]:
            h = propagate(layer(h))  # [B, N+A, d]
        h_agent = h[:, :n]  # [B, N, d]
        lin, out = self.head[0], self.head[2]
        d = h.shape[-1]
        if self.cfg.global_pool:  # head(cat(h_i, pool)) with the pool's columns once
            pooled = (h * node_mask).sum(1) / node_mask.sum(1)  # [B, d]
            per_graph = F.linear(pooled, lin.weight[:, d:], lin.bias)  # [B, d]
            if rows is None:
                z = F.linear(h_agent, lin.weight[:, :d]) + per_graph.unsqueeze(1)  # [B, N, d]
            else:
                graph_of = rows.nonzero(as_tuple=True)[0]  # [R]
                z = F.linear(h_agent[rows], lin.weight[:, :d]) + per_graph[graph_of]  # [R, d]
        else:
            z = lin(h_agent if rows is None else h_agent[rows])  # [B, N, d] or [R, d]
        return out(torch.relu(z)).squeeze(-1)  # [B, N] or [R]


def make_critic(
    config: CriticConfig | None = None, scenario: ScenarioConfig | None = None
) -> TopologyAwareCritic:
    """Factory for trainers; ``scenario`` gives ``world_size`` and ``obs_radius``."""
    return TopologyAwareCritic(config if config is not None else CriticConfig(), scenario)

"""STGGA actor: spatiotemporal gated graph attention + GRU + pointer policy (eq. 11-21).

One shared network runs every agent's local star graph (agent node i, its K observed task
nodes, one edge each). Agents share parameters; the B envs and N agents are flattened to
B*N rows internally.

Inputs (the ``SwarmEnv`` observation, see ``stagrl.env.swarm_env``):

=================  ==================  ================================================
key                shape               use
=================  ==================  ================================================
``agent``          [B, N, 6]  f32      h_i^a, agent node features
``tasks``          [B, N, K, 5] f32    h_k^m, eq. 11 task node features
``edges``          [B, N, K, 3] f32    E_ik, eq. 12 edge features
``claims``         [B, N, K, 3] f32    neighbour intent (ours; read when ``intent``)
``relayed``        [B, N, K] bool      relayed slot (ours; read when ``relay``, as a 4th
                                       edge feature)
``task_mask``      [B, N, K] bool      slot holds an observed task
``task_id``        [B, N, K] long      episode-unique id (-1 padding): follows the gate
``action_mask``    [B, N, K+1] bool    legal actions; index 0 = idle
``time_left``      [B, N] f32          time to the horizon (ours; read when ``finish``)
=================  ==================  ================================================

Recurrent state (``initial_state``): ``gru`` [B, N, H] GRU hidden (eq. 18-21), ``gate``
[B, N, K', d'] the temporal gates g_k^{t-1} of the previous step's slots (eq. 14) and
``gate_ids`` [B, N, K'] their task ids (-1 = nothing). K' may differ from this step's K.

Outputs of ``forward``: logits [B, N, K+1] over {0 = idle} U observed slots, masked by
``action_mask`` (illegal = ``MASKED_LOGIT``, so ``Categorical(logits=...)`` gives them
probability exactly 0; rows without a choice, i.e. not ``free`` when that key is given or
with idle as the only legal action, are idle with probability 1), the new state, and
extras: ``attention`` alpha [B, N, heads, K] (eq. 16), ``gate`` g [B, N, K, d'] (eq. 14;
zeros when the gate is ablated) and ``gate_scale`` [B, N, heads, K], the factor that
multiplies e_spa in eq. 15 (ones when ablated). Design choices: docs/models-notes.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stagrl.config import ScenarioConfig
from stagrl.env.observation import (
    AGENT_FEATURES,
    CLAIM_FEATURES,
    EDGE_FEATURES,
    LOCAL_KEYS,
    SLOT_KEYS,
    TASK_FEATURES,
)
from stagrl.env.rules import Kinematics
from stagrl.models.actor_config import ActorConfig
from stagrl.models.zero_padding import MASKED_LOGIT, pack_slots, unpack_slots
from stagrl.utils import check_agent_obs, check_shape

# forward() runs batches of at least BUCKET_MIN_ROWS agent rows in buckets by observed-task
# count: K <= 1, 2, 4, 8, 16, more
BUCKET_MIN_ROWS = 256
BUCKET_EDGES = (1, 2, 4, 8, 16)


class STGGAActor(nn.Module):
    """Shared decentralised actor (paper section 3.2-3.3). See the module docstring."""

    def __init__(
        self, config: ActorConfig | None = None, kinematics: Kinematics | None = None
    ) -> None:
        super().__init__()
        cfg = config if config is not None else ActorConfig()
        if not isinstance(cfg, ActorConfig):
            raise ValueError(f"config must be an ActorConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        # the scenario constants the slack inputs and the prior read (not parameters)
        self.kinematics = kinematics if kinematics is not None else Kinematics.of(ScenarioConfig())
        self.slack_rule = cfg.slack_rule()  # the prior's rule (policies/greedy.py has it too)
        d, heads = cfg.hidden, cfg.heads
        # eq. 13: W_a, W_m, W_e and a_spa = [a_a || a_m || a_e] per head (a linear score
        # of a concatenation is the sum of the three partial scores)
        self.w_a = nn.Linear(AGENT_FEATURES, d, bias=False)
        self.w_m = nn.Linear(TASK_FEATURES, d, bias=False)
        self.att_a = nn.Linear(d, heads, bias=False)
        self.att_m = nn.Linear(d, heads, bias=False)
        if cfg.edge_features:
            # ours: with relay, E_ik gets one more column, the relayed flag
            self.w_e = nn.Linear(EDGE_FEATURES + int(cfg.relay), d, bias=False)
            self.att_e = nn.Linear(d, heads, bias=False)
        if cfg.intent:
            # ours: neighbour intent enters eq. 13 beside E_ik, as one more partial score
            self.w_c = nn.Linear(CLAIM_FEATURES, d, bias=False)
            self.att_c = nn.Linear(d, heads, bias=False)
        if cfg.gate:
            # eq. 14: g = sigmoid(W_g h_k + U_g g_prev + b_g) (the bias of w_g is b_g)
            self.w_g = nn.Linear(TASK_FEATURES, d)
            self.u_g = nn.Linear(d, d, bias=False)
            # eq. 15 read-out a_g^m: e_hat^m = e_spa^m * (a_g^m . g); 1/d' starts at mean(g)
            self.a_g = nn.Parameter(torch.full((heads, d), 1.0 / d))
        # eq. 17: W^m in R^{d'' x d'} for every head, stacked
        self.w_msg = nn.Linear(d, heads * cfg.head_dim, bias=False)
        # eq. 18-21, input [z || W_a h_a]
        self.gru = nn.GRUCell(heads * cfg.head_dim + d, cfg.gru_hidden)
        # policy head: pointer over slots + idle score
        key_in = d + (d if cfg.edge_features else 0) + (d if cfg.intent else 0) + heads
        key_in += 2 if cfg.slack else 0  # ours: [slack, reachable]
        key_in += 1 if cfg.finish else 0  # ours: [finishes before the horizon]
        self.key = nn.Sequential(nn.Linear(key_in, d), nn.ReLU(), nn.Linear(d, d))
        self.query = nn.Linear(cfg.gru_hidden, d)
        self.idle = nn.Sequential(
            nn.Linear(cfg.gru_hidden, cfg.gru_hidden), nn.ReLU(), nn.Linear(cfg.gru_hidden, 1)
        )
        # start near the uniform policy over legal actions
        for layer in (self.query, self.idle[-1]):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.zeros_(layer.bias)

    # ------------------------------------------------------------------ state
    def initial_state(self, batch: int, num_agents: int) -> dict[str, Tensor]:
        """Zero state for ``batch`` envs of ``num_agents`` agents (no gates remembered)."""
        p = next(self.parameters())
        return {
            "gru": p.new_zeros(batch, num_agents, self.cfg.gru_hidden),
            "gate": p.new_zeros(batch, num_agents, 0, self.cfg.hidden),
            "gate_ids": torch.full((batch, num_agents, 0), -1, dtype=torch.long, device=p.device),
        }

    def _reset(
        self, state: dict[str, Tensor], reset: Tensor | None, b: int, n: int
    ) -> tuple[Tensor, Tensor, Tensor]:
        gru, gate, ids = state["gru"], state["gate"], state["gate_ids"]
        check_shape("state['gru']", gru, (b, n, self.cfg.gru_hidden))
        kp = ids.shape[-1] if ids.dim() == 3 else -1
        check_shape("state['gate_ids']", ids, (b, n, kp))
        check_shape("state['gate']", gate, (b, n, kp, self.cfg.hidden))
        if reset is None:
            return gru, gate, ids
        if reset.dim() == 1:
            check_shape("reset", reset, (b,))
            reset = reset.unsqueeze(1).expand(b, n)
        check_shape("reset", reset, (b, n))
        reset = reset.bool()
        keep = (~reset).to(gru.dtype)  # [B, N]
        return (
            gru * keep.unsqueeze(-1),
            gate * keep[..., None, None],
            ids.masked_fill(reset.unsqueeze(-1), -1),
        )

    # ------------------------------------------------------------------ forward
    def forward(
        self, obs: dict[str, Tensor], state: dict[str, Tensor], reset: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """One decision step for every agent. ``reset`` ([B] or [B, N] bool) zeroes the
        state of those rows first (episode starts). Returns ``(logits [B, N, K+1],
        new_state, extras)``.

        Agents are independent rows, so a large batch is run in buckets of rows with
        similar numbers of observed tasks (each padded only to its own largest K) and put
        back together: the same outputs as one padded batch, at a fraction of its cost
        when K varies (mean 2 observed tasks against a batch maximum of 9 at N = 30)."""
        b, n = check_agent_obs(obs, AGENT_FEATURES)
        mask = obs["task_mask"]
        if b * n < BUCKET_MIN_ROWS or mask.dim() != 3 or mask.shape[-1] <= BUCKET_EDGES[0]:
            return self._forward(obs, state, reset)
        return self._forward_buckets(obs, state, reset, b, n)

    def _forward_buckets(
        self, obs: dict[str, Tensor], state: dict[str, Tensor], reset: Tensor | None,
        b: int, n: int,
    ) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:  # fmt: skip
        """Each bucket's rows gathered from the slots it uses only (its own K and gate
        width), run as one padded batch and written into outputs allocated once at the
        full width (padding: what one padded batch would hold there)."""
        cfg, bn = self.cfg, b * n
        k = obs["task_mask"].shape[-1]
        count = obs["task_mask"].reshape(bn, k).sum(-1)  # [BN] observed tasks per row
        edges = torch.tensor(BUCKET_EDGES, device=count.device)
        bucket = torch.bucketize(count, edges)  # [BN]
        order = torch.argsort(bucket, stable=True)  # [BN]
        sizes = torch.bincount(bucket, minlength=len(BUCKET_EDGES) + 1).tolist()
        flat_obs = {
            key: obs[key].reshape(bn, *obs[key].shape[2:]) for key in LOCAL_KEYS if key in obs
        }
        flat_state = {key: v.reshape(bn, *v.shape[2:]) for key, v in state.items()}
        kp = flat_state["gate_ids"].shape[-1]
        # per row: observed slots, and gate slots in use (1 + the last remembered one)
        cols = torch.arange(1, kp + 1, device=count.device)
        used = torch.where(flat_state["gate_ids"] >= 0, cols, 0).amax(-1) if kp else count * 0
        widths = torch.zeros(2, len(sizes), dtype=count.dtype, device=count.device)
        widths[0].scatter_reduce_(0, bucket, count, "amax")
        widths[1].scatter_reduce_(0, bucket, used.to(count.dtype), "amax")
        kbs, kpbs = widths.tolist()
        if reset is not None:
            reset = reset.bool()
            reset = (reset.unsqueeze(1).expand(b, n) if reset.dim() == 1 else reset).reshape(bn)
        # the new gate state is as wide as one padded batch's would be: its slot count
        width = (k if cfg.masking else cfg.pad_width) if cfg.gate else 0
        dtype = self.query.weight.dtype
        logits = torch.full((bn, k + 1), MASKED_LOGIT, dtype=dtype, device=count.device)
        gru = logits.new_empty(bn, cfg.gru_hidden)
        gate = logits.new_zeros(bn, width, cfg.hidden)
        gate_ids = flat_state["gate_ids"].new_full((bn, width), -1)
        attention = logits.new_zeros(bn, cfg.heads, k)
        scale = logits.new_full((bn, cfg.heads, k), 0.0 if cfg.gate else 1.0)
        own_gate_out = not (cfg.gate and cfg.masking)  # else the extra is the new gate state
        gate_out = logits.new_zeros(bn, k, cfg.hidden) if own_gate_out else gate
        start = 0
        for size, kb, kpb in zip(sizes, kbs, kpbs, strict=True):
            if size == 0:
                continue
            rows = order[start : start + size]  # [R], this bucket's rows
            start += size
            sub = {}
            for key, v in flat_obs.items():
                if key in SLOT_KEYS:  # trim before gathering: copy only the slots in use
                    v = v[:, : kb + 1 if key == "action_mask" else kb]
                sub[key] = v.index_select(0, rows).unsqueeze(1)
            st = {
                "gru": flat_state["gru"].index_select(0, rows).unsqueeze(1),
                "gate": flat_state["gate"][:, :kpb].index_select(0, rows).unsqueeze(1),
                "gate_ids": flat_state["gate_ids"][:, :kpb].index_select(0, rows).unsqueeze(1),
            }
            reset_rows = None if reset is None else reset.index_select(0, rows)
            out, new, extra = self._forward(sub, st, reset_rows)
            logits[rows, : kb + 1] = out.squeeze(1)
            gru[rows] = new["gru"].squeeze(1)
            w = new["gate_ids"].shape[-1]
            gate[rows, :w] = new["gate"].squeeze(1)
            gate_ids[rows, :w] = new["gate_ids"].squeeze(1)
            attention[rows, :, :kb] = extra["attention"].squeeze(1)
            scale[rows, :, :kb] = extra["gate_scale"].squeeze(1)
            if own_gate_out:
                gate_out[rows, :kb] = extra["gate"].squeeze(1)
        new_state = {
            "gru": gru.view(b, n, cfg.gru_hidden),
            "gate": gate.view(b, n, width, cfg.hidden),
            "gate_ids": gate_ids.view(b, n, width),
        }
        extras = {
            "attention": attention.view(b, n, cfg.heads, k),
            "gate": gate_out.view(b, n, k, cfg.hidden),
            "gate_scale": scale.view(b, n, cfg.heads, k),
        }
        return logits.view(b, n, k + 1), new_state, extras

    def _forward(
        self, obs: dict[str, Tensor], state: dict[str, Tensor], reset: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """:meth:`forward` on one padded batch (the reference)."""
        cfg = self.cfg
        b, n, k = self._check_obs(obs)
        gru, gate, gate_ids = self._reset(state, reset, b, n)
        bn, kp = b * n, gate_ids.shape[-1]
        slots = self._slots(obs, bn, k)  # [BN, K, *]
        # the zero-padding ablation packs the observed slots into pad_width slots, all attended
        packed = slots if cfg.masking else pack_slots(slots, cfg.pad_width)  # [BN, S, *]
        s = packed["ids"].shape[1]
        a_emb = self.w_a(obs["agent"].reshape(bn, AGENT_FEATURES))  # [BN, d']
        b_gate_prev = gate.reshape(bn, kp, cfg.hidden)
        embs, e_hat, g, scale, alpha = self._attend(
            a_emb, packed, b_gate_prev, gate_ids.reshape(bn, kp)
        )

        # eq. 17: z = ||_m sum_k alpha^m_k W^m (W_m h_k)
        msg = self.w_msg(embs[0]).view(bn, s, cfg.heads, cfg.head_dim)  # [BN, S, heads, d'']
        z = torch.einsum("bhs,bshd->bhd", alpha, msg).reshape(bn, -1)  # [BN, heads*d'']

        # eq. 18-21: GRU on [z || W_a h_a]
        h = self.gru(torch.cat([z, a_emb], -1), gru.reshape(bn, cfg.gru_hidden))  # [BN, H]
        s_logits = self._head_rows(obs, h, packed, embs, e_hat)  # [BN, S+1]

        if cfg.masking:
            logits, attention, gate_out, scale_out = s_logits, alpha, g, scale
        else:
            logits, attention, gate_out, scale_out = unpack_slots(
                packed["rank"], packed["kept"], s_logits, alpha, g, scale
            )
        if cfg.gate:
            new_gate, new_ids = g.view(b, n, s, cfg.hidden), packed["ids"].view(b, n, s)
        else:
            new_gate, new_ids = gate[:, :, :0], gate_ids[:, :, :0]
        new_state = {"gru": h.view(b, n, cfg.gru_hidden), "gate": new_gate, "gate_ids": new_ids}
        extras = {
            "attention": attention.view(b, n, cfg.heads, k),
            "gate": gate_out.reshape(b, n, k, cfg.hidden),
            "gate_scale": scale_out.reshape(b, n, cfg.heads, k),
        }
        return logits.view(b, n, k + 1), new_state, extras

    def _check_obs(self, obs: dict[str, Tensor]) -> tuple[int, int, int]:
        """Check the local observation's shapes where it enters; returns (B, N, K)."""
        cfg = self.cfg
        b, n = check_agent_obs(obs, AGENT_FEATURES)
        mask = obs["task_mask"]
        k = mask.shape[-1] if mask.dim() == 3 else -1
        check_shape("obs['task_mask']", mask, (b, n, k))
        check_shape("obs['tasks']", obs["tasks"], (b, n, k, TASK_FEATURES))
        check_shape("obs['edges']", obs["edges"], (b, n, k, EDGE_FEATURES))
        check_shape("obs['task_id']", obs["task_id"], (b, n, k))
        if cfg.intent:
            check_shape("obs['claims']", obs["claims"], (b, n, k, CLAIM_FEATURES))
        if cfg.relay:
            check_shape("obs['relayed']", obs["relayed"], (b, n, k))
        check_shape("obs['action_mask']", obs["action_mask"], (b, n, k + 1))
        if cfg.finish:
            check_shape("obs['time_left']", obs["time_left"], (b, n))
        return b, n, k

    def _slots(self, obs: dict[str, Tensor], bn: int, k: int) -> dict[str, Tensor | None]:
        """The slot inputs as [BN, K, *] rows, zero (task id -1, action illegal) where no
        task is observed: ``mask`` (the attended slots), ``tasks``, ``edges`` (with relay a
        4th column, the relayed flag), ``claims`` (None without intent), ``ids``, ``amask``."""
        mask = obs["task_mask"].reshape(bn, k)  # [BN, K]
        valid = mask.unsqueeze(-1)
        edges = obs["edges"].reshape(bn, k, EDGE_FEATURES)
        if self.cfg.relay:  # ours: [unit(p_i - p_k), d/R_obs, relayed]
            flag = obs["relayed"].reshape(bn, k, 1).to(edges.dtype)
            edges = torch.cat([edges, flag], -1)
        claims = None
        if self.cfg.intent:
            claims = obs["claims"].reshape(bn, k, CLAIM_FEATURES).masked_fill(~valid, 0.0)
        amask = obs["action_mask"].reshape(bn, k + 1).clone()  # [BN, K+1]
        amask[:, 1:] &= mask
        return {
            "mask": mask,
            "tasks": obs["tasks"].reshape(bn, k, TASK_FEATURES).masked_fill(~valid, 0.0),
            "edges": edges.masked_fill(~valid, 0.0),  # [BN, K, 3 (+1)]
            "claims": claims,  # [BN, K, 3]
            "ids": obs["task_id"].reshape(bn, k).masked_fill(~mask, -1),  # [BN, K]
            "amask": amask,
        }

    def _attend(
        self, a_emb: Tensor, slots: dict[str, Tensor | None], gate_prev: Tensor, ids_prev: Tensor
    ) -> tuple[list[Tensor], Tensor, Tensor, Tensor, Tensor]:
        """Eq. 13-16 on [BN, S] slots (``mask`` = the attended ones): the slot embeddings
        ``[W_m h_k, W_e E_ik, W_c claims]`` (those in use, [BN, S, d'] each), e_hat
        [BN, heads, S], the gate g [BN, S, d'], its scale of e_spa [BN, heads, S] and alpha
        [BN, heads, S]. ``gate_prev`` [BN, K', d'] and ``ids_prev`` [BN, K']: the previous
        step's gates and their task ids."""
        cfg = self.cfg
        bn, s = slots["ids"].shape
        # eq. 13: spatial attention logits per head
        m_emb = self.w_m(slots["tasks"])  # [BN, S, d']
        embs = [m_emb]
        score = self.att_a(a_emb).unsqueeze(1) + self.att_m(m_emb)  # [BN, S, heads]
        if cfg.edge_features:
            embs.append(self.w_e(slots["edges"]))  # [BN, S, d']
            score = score + self.att_e(embs[-1])
        if cfg.intent:
            embs.append(self.w_c(slots["claims"]))  # [BN, S, d']
            score = score + self.att_c(embs[-1])
        e_spa = F.leaky_relu(score, cfg.negative_slope).transpose(1, 2)  # [BN, heads, S]

        if cfg.gate:
            # eq. 14: previous gate of the same task id (new tasks / padding: zeros)
            ids = slots["ids"]
            known = (ids >= 0).unsqueeze(-1)  # [BN, S, 1]
            match = (ids.unsqueeze(-1) == ids_prev.unsqueeze(-2)) & known  # [BN, S, K']
            g_prev = torch.bmm(match.to(m_emb.dtype), gate_prev)  # [BN, S, d']
            g = torch.sigmoid(self.w_g(slots["tasks"]) + self.u_g(g_prev))  # [BN, S, d']
            g = g * known.to(g.dtype) if cfg.masking else g
            # eq. 15: scalar e_spa^m times the head's read-out of g
            scale = torch.einsum("bsd,hd->bhs", g, self.a_g)  # [BN, heads, S]
            e_hat = e_spa * scale  # [BN, heads, S]
        else:
            g = m_emb.new_zeros(bn, s, cfg.hidden)  # [BN, S, d']
            scale = torch.ones_like(e_spa)  # [BN, heads, S]
            e_hat = e_spa

        # eq. 16: softmax over the attended slots; an agent that sees nothing gets alpha = 0
        att = slots["mask"].unsqueeze(1)  # [BN, 1, S]
        alpha = torch.softmax(e_hat.masked_fill(~att, MASKED_LOGIT), -1) * att  # [BN, heads, S]
        return embs, e_hat, g, scale, alpha

    def _head_rows(
        self, obs: dict[str, Tensor], h: Tensor, slots: dict[str, Tensor | None],
        embs: list[Tensor], e_hat: Tensor,
    ) -> Tensor:  # fmt: skip
        """[BN, S+1] logits: idle score + scaled dot-product pointer over slots, computed
        only for the rows with a choice (free, more than one legal action; ours, exact):
        elsewhere idle is the one action that matters (probability 1 here; a committed
        agent's action is ignored by the env), and the head is most of the cost of a step."""
        bn, amask = h.shape[0], slots["amask"]
        choice = amask.sum(-1) > 1  # [BN]
        if "free" in obs:
            choice &= obs["free"].reshape(bn).bool()
        rows = choice.nonzero().squeeze(-1)  # [R]
        s_logits = amask.new_full(amask.shape, MASKED_LOGIT, dtype=h.dtype)  # [BN, S+1]
        s_logits[:, 0] = 0.0
        if not rows.numel():
            return s_logits

        def pick(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.index_select(0, rows)

        left = obs["time_left"].reshape(bn) if self.cfg.finish else None
        slot_parts = [pick(e) for e in embs]
        slot_parts.append(e_hat.transpose(1, 2).index_select(0, rows))
        head = self.policy_head(
            h.index_select(0, rows),
            slot_parts,
            pick(slots["tasks"]),
            pick(slots["edges"]),
            pick(slots["claims"]),
            amask.index_select(0, rows),
            pick(left),
        )
        return s_logits.index_copy(0, rows, head)

    def pointer(self, h: Tensor, parts: list[Tensor]) -> Tensor:
        """``[R, S]`` scaled dot-product pointer scores: the key MLP on the slot features
        ``parts`` (concatenated: [W_m h_k, W_e E_ik, W_c claims, e_hat, slot extras]), the
        query from the GRU state ``h`` [R, H]."""
        key = self.key(torch.cat(parts, -1))  # [R, S, d']
        query = self.query(h)  # [R, d']
        return torch.bmm(key, query.unsqueeze(-1)).squeeze(-1) / math.sqrt(self.cfg.hidden)

    def policy_head(
        self, h: Tensor, slot_parts: list[Tensor], tasks: Tensor, edges: Tensor,
        claims: Tensor | None, legal: Tensor, time_left: Tensor | None,
        pointer: Callable[[Tensor, list[Tensor]], Tensor] | None = None,
    ) -> Tensor:  # fmt: skip
        """The policy head on the R rows with a choice: idle score + scaled dot-product
        pointer over their S slots, masked (illegal = ``MASKED_LOGIT``). ``h`` [R, H];
        ``slot_parts`` the key's per-slot inputs before the slack and clock extras
        (``[m_emb, e_emb, c_emb, e_hat]`` [R, S, *] for :meth:`pointer`); ``tasks``,
        ``edges``, ``claims`` [R, S, F] (zero at padding); ``legal`` [R, S+1] (the action
        mask and task mask); ``time_left`` [R]; ``pointer``: the scores' function
        (:meth:`pointer`, or an exact refactoring of it). Returns [R, S+1]."""
        cfg, rule = self.cfg, self.slack_rule
        parts = list(slot_parts)
        fin = None
        if cfg.slack or cfg.prior or cfg.finish:  # [R, S] each; fin only with finish
            eta, slack, fin = rule.estimates(tasks, edges, self.kinematics, time_left)
        if cfg.slack:  # ours: [slack / time scale, reachable], [R, S, 2]
            rel = (slack / self.kinematics.time_scale).clamp(-1.0, 1.0)
            parts.append(torch.stack([rel, (slack >= 0).to(rel.dtype)], -1))
        if cfg.finish:  # ours: [finishes before the horizon], [R, S, 1]
            parts.append(fin.to(h.dtype).unsqueeze(-1))
        scores = (pointer or self.pointer)(h, parts)  # [R, S]
        head = torch.cat([self.idle(h), scores], -1)  # [R, S+1]
        if cfg.yield_claimed:  # ours: claimed slots are not actions
            claimed = claims[..., 0] > 0  # [R, S]
            legal = torch.cat([legal[:, :1], legal[:, 1:] & ~claimed], -1)
        if cfg.prior:  # ours: residual over the least-slack family's rule (SlackRule)
            # with relay, relayed slots get no bonus unless within prior_reach
            relayed = edges[..., EDGE_FEATURES] > 0 if cfg.relay else None  # [R, S]
            allowed = rule.allowed(legal[:, 1:], claims, relayed, edges, self.kinematics)
            teacher = rule.pick(allowed, slack, eta, fin)  # [R]
            head = head.scatter_add(
                1, teacher.unsqueeze(-1), head.new_full((h.shape[0], 1), cfg.prior)
            )
            if cfg.commit:  # ours: no idling where the rule works
                legal = torch.cat([legal[:, :1] & (teacher == 0).unsqueeze(-1), legal[:, 1:]], -1)
        return head.masked_fill(~legal, MASKED_LOGIT)


def make_actor(
    config: ActorConfig | None = None, scenario: ScenarioConfig | None = None
) -> STGGAActor:
    """Factory for trainers. The actor reads from ``scenario`` only the constants of the
    slack inputs and the least-slack prior (observations are already normalised and the
    network is independent of N and K); None = the default scenario's."""
    if scenario is not None and not isinstance(scenario, ScenarioConfig):
        raise ValueError(f"scenario must be a ScenarioConfig, got {type(scenario).__name__}")
    kinematics = Kinematics.of(scenario) if scenario is not None else None
    return STGGAActor(config if config is not None else ActorConfig(), kinematics)

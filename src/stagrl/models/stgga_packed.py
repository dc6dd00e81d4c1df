"""The STGGA actor on packed slots: the same decisions, only the real work.

:class:`PackedSTGGA` runs :class:`~stagrl.models.stgga.STGGAActor` (``masking=True``, the
only layout it packs): :meth:`~PackedSTGGA.step` for evaluation and rollouts (no
gradients), :meth:`~PackedSTGGA.replay` for the PPO and imitation updates (gradients, from
a stored state in the reference's layout). Instead of padding every agent's star graph to
the batch's widest K, it keeps the P observed (agent, task) edges of the whole batch in one
list (``[P, F]``, agent rows in row-major order) and:

- folds the linear chains that are exact to fold: eq. 13's ``a^T W x`` becomes one
  ``[heads, F]`` matrix per node or edge kind; eq. 17's ``W^m W_m`` is applied to the
  attention-weighted sum of the 5 task features (the sum and the projection commute); the
  GRU's input weights absorb W_a (eq. 18-21); the pointer's key MLP takes the raw slot
  inputs and its second layer is folded into the query;
- takes eq. 16's softmax per agent over its own edges (segment max, exp, sum);
- computes the temporal gate g (eq. 14) once per run of (env, task, first step seen): a
  task's eq. 11 features are the same for every agent, so agents that have watched it
  since the same step hold the same g; ``U_g g_prev`` only where a previous gate exists
  (a new edge has g_prev = 0);
- runs the policy head (:meth:`STGGAActor.policy_head`, shared with the reference) only on
  the rows with a choice (free, with more than one legal action), and its key MLP only on
  their observed slots.

Every agent's GRU state and gates advance every step, exactly as in
:meth:`STGGAActor.forward`: the logits agree with it to float32 rounding (the folds change
the order of additions; ``tests/test_models.py`` holds them within 1e-4 and the argmax
equal over whole evaluation episodes of the shipped checkpoints, and the replay's
gradients equal the reference's). Rows without a choice get the reference's logits: idle
0, everything else ``MASKED_LOGIT``.

State of :meth:`~PackedSTGGA.step` (:meth:`~PackedSTGGA.initial_state`): ``t`` the step,
``gru`` [B, N, H]; per previous edge ``row`` (``e * N + i``), ``task_id``, ``start`` (its
run's first step) and ``member`` (its run) [P']; per run ``runs`` (the key) [G'] and
``gate`` [G', d']. It is not the reference's layout: :meth:`~PackedSTGGA.reference_state`
converts the rows a rollout stores.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from stagrl.env.observation import AGENT_FEATURES, CLAIM_FEATURES, EDGE_FEATURES, TASK_FEATURES
from stagrl.models.stgga import MASKED_LOGIT, STGGAActor
from stagrl.utils import check_agent_obs

_SPAN = 1 << 21  # task ids and steps below this: (env, id, step) keys fit in int64


def packs(actor: torch.nn.Module) -> bool:
    """Whether :class:`PackedSTGGA` runs ``actor``: an STGGA actor with masking (not the
    MLP baselines' actors, not the zero-padding ablation)."""
    return isinstance(actor, STGGAActor) and actor.cfg.masking


class PackedSTGGA:
    """Packed inference step of ``actor`` (see the module docstring). The folded weights are
    taken when it is built: build a new one after the actor's weights change."""

    def __init__(self, actor: STGGAActor, differentiable: bool = False) -> None:
        if not isinstance(actor, STGGAActor):
            raise ValueError(f"actor must be an STGGAActor, got {type(actor).__name__}")
        if not actor.cfg.masking:
            raise ValueError("PackedSTGGA needs masking=True (the zero-padding ablation pads)")
        self.actor = actor
        cfg = actor.cfg
        with torch.set_grad_enabled(differentiable):
            # eq. 13: a_spa^T [W_a h_a || W_m h_k || W_e E_ik] = (A_a W_a) h_a + (A_m W_m) h_k
            # + (A_e W_e) E_ik (+ the intent term, ours), one matrix per kind
            self.f_agent = actor.att_a.weight @ actor.w_a.weight  # [heads, 6]
            slot = [actor.att_m.weight @ actor.w_m.weight]  # [heads, 5]
            if cfg.edge_features:
                slot.append(actor.att_e.weight @ actor.w_e.weight)  # [heads, 3 (+1)]
            if cfg.intent:
                slot.append(actor.att_c.weight @ actor.w_c.weight)  # [heads, 3]
            self.f_slot = torch.cat(slot, 1)  # [heads, F]
            # eq. 17: sum_k alpha_k W^m (W_m h_k) = (W^m W_m) (sum_k alpha_k h_k), per head
            f_msg = actor.w_msg.weight @ actor.w_m.weight  # [heads d'', 5]
            self.f_msg = f_msg.view(cfg.heads, cfg.head_dim, TASK_FEATURES)
            # eq. 18-21: the GRU's input weights on [z || W_a h_a] = [W_z || W_h W_a] on
            # [z || h_a]
            z_width = cfg.heads * cfg.head_dim
            w_ih = actor.gru.weight_ih
            self.gru_w_ih = torch.cat([w_ih[:, :z_width], w_ih[:, z_width:] @ actor.w_a.weight], 1)
            # the pointer's key MLP, first layer on the raw slot inputs: [W1_m W_m || W1_e W_e
            # || W1_c W_c || W1_rest] on [h_k || E_ik || claims || e_hat, extras]
            d, first = cfg.hidden, actor.key[0].weight  # [d', key_in]
            blocks, at = [first[:, :d] @ actor.w_m.weight], d
            for used, layer in ((cfg.edge_features, "w_e"), (cfg.intent, "w_c")):
                if used:
                    blocks.append(first[:, at : at + d] @ getattr(actor, layer).weight)
                    at += d
            blocks.append(first[:, at:])
            self.key_w = torch.cat(blocks, 1)  # [d', 5 + 3 (+1) + 3 + heads + extras]

    def initial_state(self, batch: int, num_agents: int) -> dict[str, Tensor]:
        """Zero state for ``batch`` envs of ``num_agents`` agents (no gates remembered)."""
        p, none = self.f_slot, torch.zeros(0, dtype=torch.long)
        return {
            "t": torch.tensor(0),
            "gru": p.new_zeros(batch, num_agents, self.actor.cfg.gru_hidden),
            "row": none,
            "task_id": none,
            "start": none,
            "member": none,
            "runs": none,
            "gate": p.new_zeros(0, self.actor.cfg.hidden),
        }

    def _slot_features(self, obs: dict[str, Tensor], flat: Tensor) -> list:
        """The observation's per-slot inputs at the flat slot indices ``flat`` [P]
        (``row * K + slot``): tasks, edges (with the relayed flag, ours) and claims (ours),
        ``[P, F]`` each, as the reference reads them."""
        cfg = self.actor.cfg

        def take(key: str, width: int) -> Tensor:
            return obs[key].reshape(-1, width).index_select(0, flat)

        tasks = take("tasks", TASK_FEATURES)  # [P, 5]
        edges = take("edges", EDGE_FEATURES)  # [P, 3]
        if cfg.relay:  # ours: [unit(p_i - p_k), d/R_obs, relayed]
            flag = obs["relayed"].reshape(-1).index_select(0, flat).to(edges.dtype)
            edges = torch.cat([edges, flag.unsqueeze(-1)], -1)  # [P, 4]
        claims = take("claims", CLAIM_FEATURES) if cfg.intent else None  # [P, 3]
        return [tasks, edges, claims]

    @staticmethod
    def _lookup(prev_key: Tensor, key: Tensor) -> Tensor:
        """``[len(key)]`` position of each ``key`` in ``prev_key`` (unique), -1 if absent."""
        found = torch.full_like(key, -1)
        if prev_key.numel() == 0 or key.numel() == 0:
            return found
        sorted_key, order = torch.sort(prev_key)
        pos = torch.searchsorted(sorted_key, key).clamp_(max=sorted_key.numel() - 1)
        hit = sorted_key.index_select(0, pos) == key
        return torch.where(hit, order.index_select(0, pos), found)

    def _gates(
        self, state: dict[str, Tensor], tasks: Tensor, row: Tensor, ids: Tensor, n: int
    ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """eq. 14 for the P edges: ``(g [G, d'] of each run, run of each edge [P], gate
        state)``.

        g_k^t of agent i depends only on task k's features since the step i began to see
        k without a break (before that, g_prev = 0), and a task's eq. 11 features are the
        same for every agent. So the edges that share (env, task, first step) share g: it is
        computed once per such run, with ``U_g g_prev`` only for runs already open."""
        actor = self.actor
        t = int(state["t"])
        if ids.numel() and int(ids.max()) >= _SPAN or t >= _SPAN:
            raise ValueError(f"PackedSTGGA keys take task ids and steps below {_SPAN}")
        # the same (row, task) as the previous step continues its run; others start now
        prev = self._lookup(state["row"] * _SPAN + state["task_id"], row * _SPAN + ids)
        start = torch.full_like(ids, t)  # [P] the step each edge's run began
        cont = (prev >= 0).nonzero().squeeze(-1)
        start[cont] = state["start"].index_select(0, prev.index_select(0, cont))
        run = ((row // n) * _SPAN + ids) * _SPAN + start  # [P] (env, task, first step)
        runs, member = torch.unique(run, return_inverse=True)  # [G], [P]
        first = torch.full_like(runs, run.numel()).scatter_reduce(
            0, member, torch.arange(run.numel()), "amin"
        )  # [G] one edge of each run
        g = F.linear(tasks.index_select(0, first), actor.w_g.weight, actor.w_g.bias)  # [G, d']
        old = self._lookup(state["runs"], runs)  # [G] the run's gate of the previous step
        open_ = (old >= 0).nonzero().squeeze(-1)
        if open_.numel():
            g_prev = state["gate"].index_select(0, old.index_select(0, open_))
            g.index_add_(0, open_, F.linear(g_prev, actor.u_g.weight))
        g = torch.sigmoid_(g)
        new = {"row": row, "task_id": ids, "start": start, "member": member}
        new.update(runs=runs, gate=g)
        return g, member, new

    def _pointer(self, h: Tensor, parts: list[Tensor], slots: Tensor) -> Tensor:
        """:meth:`STGGAActor.pointer` on raw slot inputs [R, S, F], folded and on the
        observed ``slots`` [R, S] only (elsewhere 0; the head masks them): the key's first
        layer from :attr:`key_w`, its second folded into the query, since
        (W2 relu(k1) + b2) . q = relu(k1) . (W2^T q) + b2 . q."""
        actor = self.actor
        at = slots.nonzero(as_tuple=True)  # ([E'], [E']) the chosen rows' observed slots
        hidden = F.relu(F.linear(torch.cat(parts, -1)[at], self.key_w, actor.key[0].bias))
        query = actor.query(h)  # [R, d']
        second = actor.key[2]
        q_fold = (query @ second.weight).index_select(0, at[0])  # [E', d']
        edge = (hidden * q_fold).sum(-1) + (query @ second.bias).index_select(0, at[0])
        scores = hidden.new_zeros(slots.shape).index_put(at, edge)  # [R, S]
        return scores / math.sqrt(actor.cfg.hidden)

    def reference_state(self, state: dict[str, Tensor], rows: Tensor) -> dict[str, Tensor]:
        """``state`` of the agent rows ``rows`` [D] (``e * N + i``) in the reference's
        layout (:meth:`STGGAActor.initial_state`), one agent each: ``gru`` [D, 1, H],
        ``gate`` [D, 1, K', d'] and ``gate_ids`` [D, 1, K'] (K' = the most edges any of them
        had, -1 / zeros after its own): what :meth:`STGGAActor.forward` replays them from."""
        cfg = self.actor.cfg
        d = rows.numel()
        gru = state["gru"].reshape(-1, cfg.gru_hidden).index_select(0, rows).unsqueeze(1)
        if not cfg.gate or state["row"].numel() == 0 or d == 0:
            empty = gru.new_zeros(d, 1, 0, cfg.hidden)
            return {"gru": gru, "gate": empty, "gate_ids": torch.full((d, 1, 0), -1)}
        pos = torch.full((int(state["gru"].shape[0] * state["gru"].shape[1]),), -1)
        pos[rows] = torch.arange(d)
        at = pos.index_select(0, state["row"])  # [P'] which of the D rows, -1 = none
        sel = (at >= 0).nonzero().squeeze(-1)
        owner = at.index_select(0, sel)  # [S] row among the D of each kept edge
        # each kept edge's column: its rank among its row's edges (rows are contiguous)
        first = torch.ones_like(owner, dtype=torch.bool)
        first[1:] = owner[1:] != owner[:-1]
        start = torch.cummax(torch.where(first, torch.arange(owner.numel()), 0), 0).values
        col = torch.arange(owner.numel()) - start
        width = int(col.max()) + 1 if col.numel() else 0
        gate = gru.new_zeros(d, width, cfg.hidden)
        ids = torch.full((d, width), -1)
        gate[owner, col] = state["gate"].index_select(0, state["member"].index_select(0, sel))
        ids[owner, col] = state["task_id"].index_select(0, sel)
        return {"gru": gru, "gate": gate.unsqueeze(1), "gate_ids": ids.unsqueeze(1)}

    @staticmethod
    def _reset(state: dict[str, Tensor], reset: Tensor, n: int) -> dict[str, Tensor]:
        """``state`` with the envs ``reset`` [B] (or agent rows, [B, N]) cleared."""
        rows = (reset.unsqueeze(1).expand(-1, n) if reset.dim() == 1 else reset).reshape(-1)
        gru = state["gru"] * (~rows).view(state["gru"].shape[:2]).unsqueeze(-1)
        keep = (~rows.bool()).index_select(0, state["row"]).nonzero().squeeze(-1)
        out = {**state, "gru": gru}
        for key in ("row", "task_id", "start", "member"):
            out[key] = state[key].index_select(0, keep)
        return out

    @torch.no_grad()
    def step(
        self, obs: dict[str, Tensor], state: dict[str, Tensor], reset: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """One decision step for every agent: ``(logits [B, N, K+1], new_state)``;
        ``reset`` ([B] or [B, N] bool) clears those rows' state first (episode starts)."""
        b, n = check_agent_obs(obs, AGENT_FEATURES)
        if reset is not None and bool(reset.any()):
            state = self._reset(state, reset.bool(), n)
        new_state = {"t": state["t"] + 1}

        def gates(tasks: Tensor, row: Tensor, ids: Tensor) -> tuple[Tensor, Tensor]:
            g, member, carried = self._gates(state, tasks, row, ids, n)  # [G, d'], [P]
            new_state.update(carried)
            return g, member

        logits, h = self._core(obs, state["gru"].reshape(b * n, -1), gates)
        new_state["gru"] = h.view(b, n, -1)
        return logits.view(b, n, -1), new_state

    def replay(
        self, obs: dict[str, Tensor], state: dict[str, Tensor], reset: Tensor | None = None
    ) -> Tensor:
        """``[B, N, K+1]`` logits from a state in the reference's layout
        (:meth:`STGGAActor.initial_state`, e.g. each stored decision's, N = 1), with
        gradients: what the PPO update replays each decision with. The folds are taken when
        this object is built, so build it inside the step that differentiates it."""
        actor, cfg = self.actor, self.actor.cfg
        b, n = check_agent_obs(obs, AGENT_FEATURES)
        gru, gate, prev_ids = actor._reset(state, reset, b, n)
        bn = b * n
        prev_ids = prev_ids.reshape(bn, -1)  # [BN, K']
        gate = gate.reshape(bn, prev_ids.shape[1], cfg.hidden)  # [BN, K', d']

        def gates(tasks: Tensor, row: Tensor, ids: Tensor) -> tuple[Tensor, Tensor]:
            # eq. 14 on every edge: the previous gate of the same task id, zeros if none
            g = F.linear(tasks, actor.w_g.weight, actor.w_g.bias)  # [P, d']
            if prev_ids.shape[1]:
                match = prev_ids.index_select(0, row) == ids.unsqueeze(1)  # [P, K']
                seen = match.any(1).nonzero().squeeze(-1)
                if seen.numel():
                    j = match.index_select(0, seen).to(torch.int8).argmax(1)
                    g_prev = gate[row.index_select(0, seen), j]  # [S, d']
                    g = g.index_add(0, seen, F.linear(g_prev, actor.u_g.weight))
            return torch.sigmoid(g), torch.arange(row.numel())

        logits, _ = self._core(obs, gru.reshape(bn, cfg.gru_hidden), gates)
        return logits.view(b, n, -1)

    def _core(
        self, obs: dict[str, Tensor], h_prev: Tensor,
        gates: Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]],
    ) -> tuple[Tensor, Tensor]:  # fmt: skip
        """eq. 13-21 and the head on the packed edges: ``(logits [BN, K+1], h [BN, H])``.
        ``gates(tasks [P, 5], row [P], task_id [P])`` gives eq. 14's g of each edge's
        group and the group of each edge (``[G, d']``, ``[P]``)."""
        actor, cfg = self.actor, self.actor.cfg
        mask = obs["task_mask"].reshape(h_prev.shape[0], -1)  # [BN, K]
        bn, k, heads = mask.shape[0], mask.shape[1], cfg.heads
        flat = mask.reshape(-1).nonzero().squeeze(-1)  # [P] row * K + slot, row-major
        row, col = flat // k, flat % k  # [P] each
        tasks, edges, claims = self._slot_features(obs, flat)
        agent = obs["agent"].reshape(bn, AGENT_FEATURES)  # [BN, 6]

        # eq. 13: e_spa = LeakyReLU(a_spa^T [...]) per head, on the P edges only
        slot = [tasks] + ([edges] if cfg.edge_features else []) + ([claims] if cfg.intent else [])
        score = F.linear(agent, self.f_agent).index_select(0, row)  # [P, heads]
        score = score + F.linear(torch.cat(slot, -1), self.f_slot)
        e_spa = F.leaky_relu(score, cfg.negative_slope)  # [P, heads]
        if cfg.gate:
            # eq. 14: g = sigmoid(W_g h_k + U_g g_prev + b_g); g_prev = 0 for a new task
            ids = obs["task_id"].reshape(-1).index_select(0, flat)  # [P]
            g, member = gates(tasks, row, ids)  # [G, d'], [P]
            # eq. 15: e_hat = e_spa * (a_g . g), the read-out taken once per group
            e_hat = e_spa * F.linear(g, actor.a_g).index_select(0, member)  # [P, heads]
        else:
            e_hat = e_spa

        # eq. 16: softmax over each agent's own edges (segment max, exp, sum)
        index = row.unsqueeze(1).expand(-1, heads)  # [P, heads]
        top = e_hat.new_full((bn, heads), -torch.inf)
        top = top.scatter_reduce(0, index, e_hat.detach(), "amax")  # a constant shift
        ex = torch.exp(e_hat - top.index_select(0, row))  # [P, heads]
        alpha = ex / ex.new_zeros(bn, heads).index_add(0, row, ex).index_select(0, row)

        # eq. 17: z = ||_m (W^m W_m) sum_k alpha^m_k h_k; an agent that sees nothing: z = 0
        pooled = tasks.new_zeros(bn, heads, TASK_FEATURES)  # [BN, heads, 5]
        pooled = pooled.index_add(0, row, alpha.unsqueeze(-1) * tasks.unsqueeze(1))
        z = torch.einsum("bhf,hdf->bhd", pooled, self.f_msg).reshape(bn, -1)  # [BN, heads*d'']

        # eq. 18-21: GRU on [z || W_a h_a], every agent (W_a folded into the input weights)
        gru = actor.gru
        h = torch.gru_cell(
            torch.cat([z, agent], -1), h_prev, self.gru_w_ih, gru.weight_hh, gru.bias_ih,
            gru.bias_hh,
        )  # [BN, H]  # fmt: skip
        return self._head(obs, h, mask, e_hat, row, col, bn, k), h

    def _head(
        self, obs: dict[str, Tensor], h: Tensor, mask: Tensor, e_hat: Tensor,
        row: Tensor, col: Tensor, bn: int, k: int,
    ) -> Tensor:  # fmt: skip
        """``[BN, K+1]`` logits: the reference head on the rows with a choice, trimmed to
        their widest slot; idle 0 and the rest masked elsewhere."""
        actor, cfg = self.actor, self.actor.cfg
        legal = obs["action_mask"].reshape(bn, k + 1).clone()  # [BN, K+1]
        legal[:, 1:] &= mask
        choice = legal.sum(-1) > 1  # [BN]
        if "free" in obs:
            choice &= obs["free"].reshape(bn).bool()
        logits = h.new_full((bn, k + 1), MASKED_LOGIT)
        logits[:, 0] = 0.0
        rows = choice.nonzero().squeeze(-1)  # [R]
        if rows.numel() == 0:
            return logits
        cols = torch.arange(1, k + 1)
        w = int(torch.where(mask.index_select(0, rows), cols, 0).max())  # widest chosen row
        r = rows.numel()
        r_flat = (rows.unsqueeze(1) * k + torch.arange(w)).reshape(-1)  # [R W]
        keep = mask.reshape(-1).index_select(0, r_flat).view(r, w, 1)
        tasks, edges, claims = (
            None if x is None else x.view(r, w, -1).masked_fill(~keep, 0.0)
            for x in self._slot_features(obs, r_flat)
        )
        # eq. 15's e_hat on the chosen rows' slots (zero at padding, as in the reference)
        pos = torch.full((bn,), -1, dtype=torch.long)
        pos[rows] = torch.arange(r)
        sel = (pos.index_select(0, row) >= 0).nonzero().squeeze(-1)
        r_e_hat = e_hat.new_zeros(r, w, cfg.heads)  # [R, W, heads]
        r_e_hat[pos[row[sel]], col[sel]] = e_hat.index_select(0, sel)
        left = obs["time_left"].reshape(bn).index_select(0, rows) if cfg.finish else None
        slot_parts = [tasks] + ([edges] if cfg.edge_features else [])
        slot_parts += [claims] if cfg.intent else []
        head = actor.policy_head(
            h.index_select(0, rows),
            [*slot_parts, r_e_hat],
            tasks,
            edges,
            claims,
            legal.index_select(0, rows)[:, : w + 1],
            left,
            functools.partial(self._pointer, slots=keep.squeeze(-1)),
        )
        logits[rows, : w + 1] = head
        return logits


def replay_logits(
    actor: torch.nn.Module, obs: dict[str, Tensor], states: dict[str, Tensor], reset: Tensor
) -> Tensor:
    """The logits of stored decisions replayed from their states (reference layout), with
    gradients: :meth:`PackedSTGGA.replay` for an STGGA actor with masking, the actor's own
    forward otherwise (MLP actors, the zero-padding ablation)."""
    if packs(actor):
        return PackedSTGGA(actor, differentiable=True).replay(obs, states, reset)
    logits, _, _ = actor(obs, states, reset)
    return logits

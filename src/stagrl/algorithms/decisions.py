"""Decision-point rollouts for PPO (the ``"decision"`` engine; docs/training-notes.md).

Only about 3 % of agent-steps are decisions (a free agent with more than one legal
action); at every other step the action is forced and carries no policy gradient. This
buffer keeps what the update needs and nothing else:

- per **decision** d (``D`` in all): the agent's local observation, its actor state before
  the step (so the step can be replayed exactly), action, log pi_old, the env step t, the
  agent index and the index of its **graph**;
- per **graph** g (``G``: an env at a step where at least one agent decides): the critic's
  global observation, once for all agents deciding there;
- the per-step rewards ``[T, E, N]`` and dones ``[T, E]``, which :func:`~.gae.smdp_gae`
  accumulates between decisions (gamma^dt: a semi-MDP).

Variable widths (observed slots K, global task columns A, gate slots K') are padded with
:func:`pad_cat` (the :func:`~.buffers.pad_stack` fill: ``False``, ``-1``, ``0``), and trimmed
again to what each minibatch uses.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

from stagrl.algorithms.buffers import pad_value
from stagrl.env.observation import GLOBAL_SLOT_KEYS, LOCAL_KEYS, SLOT_KEYS

# DecisionRollout.cache_propagation keeps the nonzeros of every graph's eq. 24 matrix when
# they fit in this many bytes (a few hundred per graph at N = 30: about 10 kB); otherwise
# each pass rebuilds them
PROPAGATION_CACHE_BYTES = 1 << 30


def pad_cat(tensors: list[Tensor]) -> Tensor:
    """Concatenate along dim 0, padding every other dim to the largest size (fill: ``False``
    for bool, ``-1`` for integers, ``0`` for floats)."""
    if not tensors:
        raise ValueError("pad_cat needs at least one tensor")
    first = tensors[0]
    shape = [max(t.shape[d] for t in tensors) for d in range(1, first.dim())]
    if all(list(t.shape[1:]) == shape for t in tensors):
        return torch.cat(tensors)
    out = first.new_full((sum(t.shape[0] for t in tensors), *shape), pad_value(first.dtype))
    row = 0
    for t in tensors:
        out[(slice(row, row + t.shape[0]), *(slice(0, s) for s in t.shape[1:]))] = t
        row += t.shape[0]
    return out


def decision_mask(obs: dict[str, Tensor]) -> Tensor:
    """``[E, N]`` bool: the agent is free and has more than one legal action (with only
    idle legal, log pi = 0 and the step carries no policy gradient)."""
    return obs["free"] & (obs["action_mask"].sum(-1) > 1)


def _trim(obs: dict[str, Tensor], mask_key: str, keys: tuple[str, ...], dim: int) -> None:
    """Cut the slot dim ``dim`` of ``keys`` to the slots that ``mask_key`` uses anywhere
    (``action_mask`` keeps one more column: idle)."""
    used = obs[mask_key].flatten(0, dim - 1).any(0).nonzero()
    width = int(used.max()) + 1 if used.numel() else 0
    for key in keys:
        if key in obs:
            extra = 1 if key == "action_mask" else 0
            obs[key] = obs[key].narrow(dim, 0, min(width + extra, obs[key].shape[dim]))


@dataclass
class DecisionRollout:
    """One iteration's decisions and graphs (see the module docstring). Decision fields are
    ``[D, ...]`` (``obs`` and ``states`` ``[D, 1, ...]``: one agent per row), graph fields
    ``[G, ...]``."""

    obs: dict[str, Tensor]  # local keys, [D, 1, ...]
    states: dict[str, Tensor]  # actor state before the step, [D, 1, ...]
    resets: Tensor  # [D] bool, the step starts an episode
    actions: Tensor  # [D] long
    logp: Tensor  # [D] log pi_old
    values: Tensor  # [D] V(S_t) of the deciding agent, return units (evaluate_graphs)
    step: Tensor  # [D] long, t
    env: Tensor  # [D] long, e
    agent: Tensor  # [D] long, i
    graph: Tensor  # [D] long, index into the graph fields
    graph_obs: dict[str, Tensor]  # critic keys, [G, ...]
    graph_decides: Tensor  # [G, N] bool, which agents decide in the graph
    rewards: Tensor  # [T, E, N]
    dones: Tensor  # [T, E]
    advantages: Tensor | None = None  # [D], set by prepare
    returns: Tensor | None = None  # [D]
    graph_returns: Tensor | None = None  # [G, N], returns at the deciding agents
    # eq. 24's nonzeros per graph (cache_propagation): index [3, nnz] (graph, row, column),
    # values [2, nnz] (the entry and its transpose's), the graphs' first entries [G + 1]
    propagation: tuple[Tensor, Tensor, Tensor] | None = None

    @property
    def num_decisions(self) -> int:
        return int(self.actions.shape[0])

    def dense(self, x: Tensor) -> Tensor:
        """Scatter a per-decision ``[D]`` tensor into ``[T, E, N]`` (0 elsewhere)."""
        out = x.new_zeros(self.rewards.shape)
        out[self.step, self.env, self.agent] = x
        return out

    def actor_minibatches(
        self, num_minibatches: int, generator: torch.Generator
    ) -> Iterator[tuple[dict[str, Tensor], dict[str, Tensor], Tensor, Tensor]]:
        """Shuffled decisions in ``num_minibatches`` parts: ``(obs, states, resets, index)``
        with observation slots trimmed to the part's largest K."""
        order = torch.randperm(self.num_decisions, generator=generator)
        for idx in order.tensor_split(num_minibatches):
            if idx.numel() == 0:
                continue
            obs = {k: v.index_select(0, idx) for k, v in self.obs.items()}
            _trim(obs, "task_mask", SLOT_KEYS, 2)
            states = {k: v.index_select(0, idx) for k, v in self.states.items()}
            yield obs, states, self.resets[idx], idx

    def graph_obs_at(self, idx: Tensor) -> dict[str, Tensor]:
        """The critic observation of graphs ``idx``, trimmed to their largest A (with the
        cached propagation entries of these graphs, renumbered 0 .. len(idx) - 1)."""
        obs = {k: v.index_select(0, idx) for k, v in self.graph_obs.items()}
        _trim(obs, "global_task_mask", GLOBAL_SLOT_KEYS, 1)
        if self.propagation is not None:
            index, values, first = self.propagation
            counts = first[1:][idx] - first[:-1][idx]  # [B]
            starts = first[:-1][idx] - (counts.cumsum(0) - counts)  # [B]
            total = int(counts.sum())
            at = torch.repeat_interleave(starts, counts, output_size=total)
            at += torch.arange(total)  # [nnz] positions of the graphs' entries, in idx order
            rows = torch.repeat_interleave(torch.arange(idx.numel()), counts, output_size=total)
            obs["propagation_index"] = torch.cat([rows.unsqueeze(0), index[1:, at]])
            obs["propagation_values"] = values[:, at]
        return obs

    def cache_propagation(
        self, build: Callable[[dict[str, Tensor]], Tensor], chunk: int = 256,
        max_bytes: int = PROPAGATION_CACHE_BYTES,
    ) -> bool:  # fmt: skip
        """Build every graph's parameter-free propagation matrix once (``build``, e.g.
        ``TopologyAwareCritic.propagation``: eq. 24, ``[B, N+A, N+A]``, each entry
        independent of the padding width) and keep its nonzeros between real nodes
        (:func:`~stagrl.models.tac_critic.propagation_entries`), handed to the critic in
        every later :meth:`graph_obs_at`, so the epochs do not rebuild them: the same
        values bit for bit. Skipped (False) when the entries would take more than
        ``max_bytes``."""
        from stagrl.models.tac_critic import propagation_entries

        before, self.propagation = self.propagation, None
        g, n = self.graph_decides.shape
        indices, values = [], []
        idx = self.by_size(torch.arange(g))
        for part in idx.split(chunk):
            obs = self.graph_obs_at(part)
            matrices = build(obs)  # [c, n + a, n + a], a of the chunk
            # a padded task node's only entry is its diagonal 1: leave it out
            tmask = obs["global_task_mask"].to(matrices.dtype)  # [c, a]
            matrices.diagonal(dim1=1, dim2=2)[:, n:].mul_(tmask)
            index, vals = propagation_entries(matrices)  # [3, nnz], [2, nnz]
            index[0] = part[index[0]]  # graph numbers of the rollout
            indices.append(index)
            values.append(vals)
        index, vals = torch.cat(indices, 1), torch.cat(values, 1)
        if index.numel() * index.element_size() + vals.numel() * vals.element_size() > max_bytes:
            self.propagation = before
            return False
        # in graph order: a graph's entries are one run, in row-major order; move each run
        first = torch.zeros(g + 1, dtype=torch.long)
        first[1:] = torch.bincount(index[0], minlength=g).cumsum(0)
        at = torch.arange(index.shape[1])  # [nnz]
        starts = torch.ones_like(index[0], dtype=torch.bool)
        starts[1:] = index[0, 1:] != index[0, :-1]
        run_start = torch.cummax(torch.where(starts, at, 0), 0).values  # [nnz]
        dest = first[index[0]] + at - run_start  # [nnz]
        ordered, ordered_vals = torch.empty_like(index), torch.empty_like(vals)
        ordered[:, dest], ordered_vals[:, dest] = index, vals
        self.propagation = (ordered, ordered_vals, first)
        return True

    def critic_minibatches(
        self, num_minibatches: int, generator: torch.Generator, chunk: int = 256
    ) -> Iterator[tuple[list[dict[str, Tensor]], Tensor]]:
        """Shuffled graphs in ``num_minibatches`` parts: ``(chunks, index)``. A part's graphs
        are ordered by their number of open tasks and cut into chunks of at most ``chunk``
        graphs, each trimmed to its own largest A, so a dense critic does not pay for the
        rollout's largest graph everywhere; ``index`` lists the part's graphs in chunk order
        (the critic's outputs of the chunks, concatenated, line up with it)."""
        order = torch.randperm(self.graph_decides.shape[0], generator=generator)
        for idx in order.tensor_split(num_minibatches):
            if idx.numel() == 0:
                continue
            idx = self.by_size(idx)
            yield [self.graph_obs_at(part) for part in idx.split(chunk)], idx

    def by_size(self, idx: Tensor) -> Tensor:
        """Graphs ``idx`` ordered by their number of open tasks (stable)."""
        sizes = self.graph_obs["global_task_mask"][idx].sum(-1)
        return idx[torch.argsort(sizes, stable=True)]

    def evaluate_graphs(self, critic: Callable[[dict[str, Tensor]], Tensor],
                        chunk: int = 256) -> None:  # fmt: skip
        """Set :attr:`values` from ``critic(obs) -> [B, N]`` (return units) run once over
        every graph, in chunks of similar size: the rollout's actions never read the
        critic, so its values can wait for the end of the rollout."""
        idx = self.by_size(torch.arange(self.graph_decides.shape[0]))
        values = torch.cat([critic(self.graph_obs_at(part)) for part in idx.split(chunk)])
        graph_values = torch.empty_like(values)  # [G, N]
        graph_values[idx] = values
        self.values = graph_values[self.graph, self.agent]


class DecisionBuffer:
    """Collects a rollout step by step, keeping decisions and their graphs only."""

    def __init__(self) -> None:
        self._dec: list[dict[str, Tensor]] = []
        self._graphs: list[dict[str, Tensor]] = []
        self._rewards: list[Tensor] = []
        self._dones: list[Tensor] = []
        self._num_graphs = 0

    def __len__(self) -> int:
        return len(self._rewards)

    @staticmethod
    def graph_keys(obs: dict[str, Tensor]) -> list[str]:
        """Observation keys a centralised critic may read: all but the per-slot local ones."""
        return [k for k in obs if k not in SLOT_KEYS]

    def add(
        self,
        obs: dict[str, Tensor],
        state: dict[str, Tensor] | Callable[[Tensor], dict[str, Tensor]],
        reset: Tensor,
        decides: Tensor,
        actions: Tensor,
        logp: Tensor,
    ) -> None:
        """Store step t's decisions: ``decides [E, N]`` bool, the actor ``state`` the actions
        were computed from (before ``reset [E]`` is applied: ``[E, N, ...]`` tensors, or a
        function of the deciding rows ``e * N + i`` [D] that gives their ``[D, 1, ...]``
        state), ``actions``/``logp`` ``[E, N]``; the graphs ``decides.any(1)`` are kept for
        :meth:`DecisionRollout.evaluate_graphs`."""
        t = len(self._rewards)
        e_idx, a_idx = decides.nonzero(as_tuple=True)  # [D_t] each
        if callable(state):
            rows_state = state(e_idx * decides.shape[1] + a_idx)
        else:
            rows_state = {k: v[e_idx, a_idx].unsqueeze(1) for k, v in state.items()}
        graphs = decides.any(1)  # [E]
        g_of_env = torch.cumsum(graphs.long(), 0) - 1 + self._num_graphs  # [E]
        if e_idx.numel():
            self._dec.append(
                {
                    **{f"obs.{k}": obs[k][e_idx, a_idx].unsqueeze(1) for k in LOCAL_KEYS},
                    **{f"state.{k}": v for k, v in rows_state.items()},
                    "resets": reset[e_idx].bool(),
                    "actions": actions[e_idx, a_idx],
                    "logp": logp[e_idx, a_idx],
                    "step": torch.full_like(e_idx, t),
                    "env": e_idx,
                    "agent": a_idx,
                    "graph": g_of_env[e_idx],
                }
            )
            self._graphs.append(
                {
                    **{f"obs.{k}": obs[k][graphs] for k in self.graph_keys(obs)},
                    "decides": decides[graphs],
                }
            )
            self._num_graphs += int(graphs.sum())

    def add_step(self, rewards: Tensor, dones: Tensor) -> None:
        """The rewards ``[E, N]`` and dones ``[E]`` of the step just taken (call once per
        step, after :meth:`add`)."""
        self._rewards.append(rewards)
        self._dones.append(dones.bool())

    def finish(self) -> DecisionRollout:
        if not self._rewards:
            raise RuntimeError("empty rollout")
        rewards, dones = torch.stack(self._rewards), torch.stack(self._dones)
        if not self._dec:
            # a scenario in which no agent ever chooses (too few steps or tasks): the user's
            # input, so a ValueError, one line from the CLI
            raise ValueError(
                "the rollout holds no decision: no agent ever had a task to choose; give "
                "the scenario more steps, tasks or agents (--set horizon=..., --rate)"
            )
        dec = {k: pad_cat([d[k] for d in self._dec]) for k in self._dec[0]}
        gr = {k: pad_cat([g[k] for g in self._graphs]) for k in self._graphs[0]}

        def sub(src: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
            return {k[len(prefix) :]: v for k, v in src.items() if k.startswith(prefix)}

        return DecisionRollout(
            obs=sub(dec, "obs."),
            states=sub(dec, "state."),
            resets=dec["resets"],
            actions=dec["actions"],
            logp=dec["logp"],
            values=torch.full(dec["logp"].shape, math.nan),
            step=dec["step"],
            env=dec["env"],
            agent=dec["agent"],
            graph=dec["graph"],
            graph_obs=sub(gr, "obs."),
            graph_decides=gr["decides"],
            rewards=rewards,
            dones=dones,
        )

"""Rollout storage for recurrent PPO: padded ``[T, E, ...]`` tensors and chunked minibatches.

A rollout is T steps of E envs. Observations change width from step to step (K observed
slots, A global task columns), so :func:`pad_stack` pads every step to the rollout's largest
shape: float with 0, bool with False, integer (task ids) with -1, which the models read as
padding (changing no output). The actor's recurrent state is stored at every chunk start
(t = 0, L, 2L, ...), padded the same way (gate states to the largest slot width with ids -1),
so each chunk of L steps can be replayed from its own start state during the update (data
chunks as in MAPPO's recurrent generator).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

# SwarmEnv observation keys (stagrl.env.observation.OBS_SPEC): per-agent local ones
# [E, N, ...] feed the decentralised actor; slot-indexed ones share the K (resp. A) dim
# that padding widens
from stagrl.env.observation import GLOBAL_SLOT_KEYS, LOCAL_KEYS, SLOT_KEYS


def pad_value(dtype: torch.dtype) -> bool | int | float:
    """Padding value: ``False`` for bool, ``-1`` for integers (ids), ``0`` for floats."""
    if dtype == torch.bool:
        return False
    return 0.0 if dtype.is_floating_point else -1


def pad_stack(tensors: list[Tensor]) -> Tensor:
    """Stack along a new dim 0, padding every other dim to the largest size in the list
    (fill: ``False`` for bool, ``-1`` for integers, ``0`` for floats)."""
    if not tensors:
        raise ValueError("pad_stack needs at least one tensor")
    first = tensors[0]
    if any(t.dim() != first.dim() or t.dtype != first.dtype for t in tensors):
        raise ValueError("pad_stack: tensors must share dim count and dtype")
    shape = [max(t.shape[d] for t in tensors) for d in range(first.dim())]
    if all(list(t.shape) == shape for t in tensors):
        return torch.stack(tensors)
    out = first.new_full((len(tensors), *shape), pad_value(first.dtype))
    for i, t in enumerate(tensors):
        out[(i, *(slice(0, s) for s in t.shape))] = t
    return out


def _pad_time(x: Tensor, length: int, fill: bool | int | float | None = None) -> Tensor:
    """Pad dim 0 of ``x [T, ...]`` to ``length`` with ``fill`` (default: the
    :func:`pad_stack` fill)."""
    if x.shape[0] == length:
        return x
    fill = pad_value(x.dtype) if fill is None else fill
    tail = x.new_full((length - x.shape[0], *x.shape[1:]), fill)
    return torch.cat([x, tail])


@dataclass
class Rollout:
    """One iteration's data, time-major ``[T, E, ...]``.

    The update cuts it into data chunks of ``chunk`` steps per env; when T is not a
    multiple of ``chunk`` the last chunk is padded in time, and padded steps enter no loss
    (``Minibatch.valid``)."""

    obs: dict[str, Tensor]  # each [T, E, ...], padded to the rollout's largest K and A
    actions: Tensor  # [T, E, N] long
    logp: Tensor  # [T, E, N] log pi_old(a_t | o_t)
    values: Tensor  # [T+1, E, N] V(S_t) in return units (denormalised)
    rewards: Tensor  # [T, E, N]
    dones: Tensor  # [T, E] bool, episode ended with step t
    resets: Tensor  # [T, E] bool, step t starts an episode (recurrent state zeroed)
    decision: Tensor  # [T, E, N] bool, the agent made a choice at step t (eq. 25, 28)
    states: dict[str, Tensor]  # each [C, E, ...]: actor state before steps 0, L, 2L, ...
    chunk: int  # L
    advantages: Tensor | None = None  # [T, E, N], set after GAE
    returns: Tensor | None = None  # [T, E, N]

    @property
    def num_chunks(self) -> int:
        """C * E, the number of (chunk, env) sequences."""
        t, e = self.actions.shape[:2]
        return -(-t // self.chunk) * e

    def _seq(self, x: Tensor, fill: bool | int | float | None = None) -> Tensor:
        """``[T, E, ...] -> [C*E, L, ...]``: sequence c*E + e is env e, steps cL .. cL+L-1
        (time padding: ``fill``, or the observation padding when None)."""
        e, length = x.shape[1], self.chunk
        c = -(-x.shape[0] // length)
        x = _pad_time(x, c * length, fill)
        return (
            x.reshape(c, length, e, *x.shape[2:])
            .transpose(1, 2)
            .reshape(c * e, length, *x.shape[2:])
        )

    def minibatches(self, num_minibatches: int, generator: torch.Generator) -> Iterator[Minibatch]:
        """Shuffle the C*E sequences and yield ``num_minibatches`` minibatches of them."""
        total = self.num_chunks
        if total < num_minibatches:
            raise ValueError(
                f"{total} data chunks cannot fill {num_minibatches} minibatches; use fewer "
                "minibatches, more envs or a shorter chunk length"
            )
        if self.advantages is None or self.returns is None:
            raise RuntimeError("compute advantages and returns before the update")
        valid = torch.ones(self.actions.shape[:2], dtype=torch.bool)  # [T, E]
        fields = {
            "actions": self.actions,
            "logp": self.logp,
            "values": self.values[:-1],
            "resets": self.resets,
            "decision": self.decision,
            "valid": valid,
            "advantages": self.advantages,
            "returns": self.returns,
        }
        seq = {k: self._seq(v, 0) for k, v in fields.items()}  # each [C*E, L, ...]
        seq_obs = {k: self._seq(v) for k, v in self.obs.items()}
        seq_states = {k: v.reshape(total, *v.shape[2:]) for k, v in self.states.items()}
        order = torch.randperm(total, generator=generator)
        for idx in order.tensor_split(num_minibatches):

            def pick(x: Tensor, idx: Tensor = idx) -> Tensor:
                return x[idx].transpose(0, 1)  # [L, B_mb, ...]

            yield Minibatch(
                obs={k: pick(v) for k, v in seq_obs.items()},
                states={k: v[idx] for k, v in seq_states.items()},
                **{k: pick(v) for k, v in seq.items()},
            )


@dataclass
class Minibatch:
    """A set of chunks, time-major: every field ``[L, B_mb, ...]`` (``states``: ``[B_mb, ...]``,
    the actor state before each chunk's first step)."""

    obs: dict[str, Tensor]
    states: dict[str, Tensor]
    actions: Tensor  # [L, B, N]
    logp: Tensor  # [L, B, N]
    values: Tensor  # [L, B, N]
    resets: Tensor  # [L, B]
    decision: Tensor  # [L, B, N]
    valid: Tensor  # [L, B], False on time padding
    advantages: Tensor  # [L, B, N]
    returns: Tensor  # [L, B, N]

    def actor_rows(self) -> ActorBatch:
        """The chunks of the agents that make a decision in them, one agent per row.

        A decentralised actor treats agents independently (the local keys only), so a
        (chunk, agent) pair without a decision step adds nothing to eq. 25 or 28 and is
        left out; replay also stops after the last decision step. Observation slots that
        are padding in every kept row are trimmed."""
        b_idx, a_idx = self.decision.any(0).nonzero(as_tuple=True)  # [R] each
        steps = self.decision.any(2).any(1).nonzero()  # steps with any decision
        length = int(steps.max()) + 1 if steps.numel() else 0
        obs = {k: self.obs[k][:length, b_idx, a_idx].unsqueeze(2) for k in LOCAL_KEYS}
        used = obs["task_mask"].flatten(0, 2).any(0).nonzero()  # [K_used, 1]
        k = int(used.max()) + 1 if used.numel() else 0
        for key in SLOT_KEYS:
            obs[key] = obs[key][:, :, :, : k + 1 if key == "action_mask" else k]

        def rows(x: Tensor) -> Tensor:
            return x[:length, b_idx, a_idx].unsqueeze(-1)  # [L', R, 1]

        return ActorBatch(
            obs=obs,
            states={key: v[b_idx, a_idx].unsqueeze(1) for key, v in self.states.items()},
            resets=self.resets[:length, b_idx],
            actions=rows(self.actions),
            logp=rows(self.logp),
            advantages=rows(self.advantages),
            decision=rows(self.decision),
        )

    def critic_obs(self) -> dict[str, Tensor]:
        """The observation flattened to ``[L * B, ...]`` with global task columns that are
        padding everywhere in the minibatch trimmed."""
        length, b = self.actions.shape[:2]
        obs = {k: v.reshape(length * b, *v.shape[2:]) for k, v in self.obs.items()}
        used = obs["global_task_mask"].any(0).nonzero()
        a = int(used.max()) + 1 if used.numel() else 0
        for key in GLOBAL_SLOT_KEYS:
            obs[key] = obs[key][:, :a]
        return obs


@dataclass
class ActorBatch:
    """Per-agent rows of a minibatch for the actor: ``obs`` (local keys) ``[L, R, 1, ...]``,
    ``states`` ``[R, 1, ...]``, ``resets`` ``[L, R]``, the rest ``[L, R, 1]``."""

    obs: dict[str, Tensor]
    states: dict[str, Tensor]
    resets: Tensor
    actions: Tensor
    logp: Tensor
    advantages: Tensor
    decision: Tensor


class RolloutBuffer:
    """Collects one rollout step by step; :meth:`finish` pads and stacks it into a
    :class:`Rollout`."""

    def __init__(self, chunk: int) -> None:
        if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk <= 0:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        self.chunk = chunk
        self._steps: list[dict[str, Tensor]] = []
        self._obs: list[dict[str, Tensor]] = []
        self._states: list[dict[str, Tensor]] = []

    def __len__(self) -> int:
        return len(self._steps)

    def add(
        self,
        obs: dict[str, Tensor],
        state: dict[str, Tensor],
        actions: Tensor,
        logp: Tensor,
        values: Tensor,
        rewards: Tensor,
        dones: Tensor,
        resets: Tensor,
    ) -> None:
        """Store step t: the observation and the actor state the actions were computed from
        (the state only at chunk starts), actions [E, N], their log-probs [E, N], values
        [E, N], rewards [E, N], dones [E] and resets [E]."""
        if len(self._steps) % self.chunk == 0:
            self._states.append({k: v.detach() for k, v in state.items()})
        self._obs.append(obs)
        self._steps.append(
            {
                "actions": actions,
                "logp": logp,
                "values": values,
                "rewards": rewards,
                "dones": dones.bool(),
                "resets": resets.bool(),
            }
        )

    def finish(self, last_values: Tensor) -> Rollout:
        """Stack the steps; ``last_values`` [E, N] = V of the state after the last step."""
        if not self._steps:
            raise RuntimeError("empty rollout")
        stacked = {k: torch.stack([s[k] for s in self._steps]) for k in self._steps[0]}
        obs = {k: pad_stack([o[k] for o in self._obs]) for k in self._obs[0]}
        # a decision step: the agent is free and has more than one legal action (with only
        # "idle" legal, log pi = 0 and the step carries no policy gradient)
        decision = obs["free"] & (obs["action_mask"].sum(-1) > 1)  # [T, E, N]
        return Rollout(
            obs=obs,
            actions=stacked["actions"],
            logp=stacked["logp"],
            values=torch.cat([stacked["values"], last_values.unsqueeze(0)]),
            rewards=stacked["rewards"],
            dones=stacked["dones"],
            resets=stacked["resets"],
            decision=decision,
            states={k: pad_stack([s[k] for s in self._states]) for k in self._states[0]},
            chunk=self.chunk,
        )

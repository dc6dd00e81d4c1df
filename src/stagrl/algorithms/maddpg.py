"""MADDPG with discretised actions (paper section 4.2): pure losses and a replay buffer.

The actor is deterministic: its output is a continuous vector (one score per action of
{idle} U the K_pad padded slots) "mapped to discrete task indices". As in MADDPG's
discrete-action version (Lowe et al. 2017, the openai/maddpg code), the mapping is a
Gumbel-softmax during training (a hard Gumbel-max sample to act, the soft relaxation in
the actor loss, so the critic's gradient reaches the actor) and an argmax at evaluation.

Critic: one network with shared parameters, Q_i(s, a_1..a_N) per agent i
(``stagrl.models.mlp.QCritic``), with target copies of actor and critic updated by Polyak
averaging. An action enters the critic as the embedding of :func:`action_embedding`; a
committed agent's action is ignored by the env, so its embedding is zero (its target is in
the state). Choices and the settings against BenchMARL / openai MADDPG:
docs/paper-notes.md ("MADDPG baseline") and docs/training-notes.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stagrl.algorithms.ppo import NonFiniteError, explained_variance
from stagrl.models.mlp import slot_tasks as slot_task_features
from stagrl.utils import ConfigBase, doc_field, is_num


@dataclass(frozen=True)
class MADDPGConfig(ConfigBase):
    """MADDPG hyper-parameters (references: openai/maddpg, BenchMARL; differences are in
    docs/training-notes.md). One iteration = ``num_envs`` whole episodes collected, then
    ``updates_per_iteration`` gradient steps: the same env steps per iteration as PPO."""

    num_envs: int = doc_field(
        "envs E rolled out side by side; one iteration = E episodes", default=8
    )
    actor_lr: float = doc_field("actor Adam learning rate", default=1e-3)
    critic_lr: float = doc_field("critic Adam learning rate", default=1e-3)
    gamma: float = doc_field("discount gamma", default=0.99)
    tau: float = doc_field("Polyak factor of the target networks", default=0.05)
    batch_size: int = doc_field("joint transitions per gradient step", default=1024)
    buffer_size: int = doc_field(
        "replay capacity in joint transitions (all N agents)", default=50_000
    )
    updates_per_iteration: int = doc_field("gradient steps after each collection", default=100)
    learning_starts: int = doc_field(
        "joint transitions in the buffer before the first gradient step", default=2_400
    )
    temperature: float = doc_field("Gumbel-softmax temperature (actor loss)", default=1.0)
    eps_start: float = doc_field(
        "exploration: probability of a uniformly random legal action at env step 0", default=1.0
    )
    eps_end: float = doc_field("exploration probability after eps_decay_steps", default=0.05)
    eps_decay_steps: int = doc_field(
        "env steps of the linear exploration decay (then eps_end)", default=38_400
    )
    max_grad_norm: float = doc_field("gradient-norm clip per network; 0 disables it", default=0.5)
    logit_reg: float = doc_field(
        "actor output regulariser: coef * mean square of the legal logits (openai 1e-3)",
        default=1e-3,
    )
    team_q: bool = doc_field(
        "each agent's Q learns the team's mean reward instead of the agent's own (the "
        "cooperative MADDPG setting; ours): under the team reward the flight is the "
        "agent's own cost but a start pays it only 1/N (docs/results.md, MADDPG on the "
        "same inputs)",
        default=False,
    )
    bc_teacher: str = doc_field(
        "a local allocator to imitate first (e.g. 'least-slack-yield'; '' = none): in the "
        "imitation iterations the teacher acts in a share of the envs falling from 1 to 0 "
        "(DAgger mixing), the actor is fitted to its labels at every decision and the critic "
        "takes its TD steps without actor steps; then MADDPG (ours)",
        default="",
    )
    bc_iterations: int = doc_field(
        "iterations of the imitation phase before MADDPG (with bc_teacher)", default=0
    )
    bc_relayed: bool = doc_field(
        "the teacher may take relayed slots (ScenarioConfig.relay_hops); False: hidden from it",
        default=True,
    )
    bc_lr: float = doc_field(
        "imitation: the actor's learning rate while it is fitted to the labels (0 = actor_lr)",
        default=0.0,
    )
    bc_epochs: int = doc_field(
        "imitation: passes over each iteration's labelled decisions (minibatches of batch_size)",
        default=4,
    )

    def __post_init__(self) -> None:
        need = self.need
        self.need_imitation()
        self.need_bools("team_q")
        self.need_positive_ints(
            "num_envs",
            "batch_size",
            "buffer_size",
            "updates_per_iteration",
            "eps_decay_steps",
            "bc_epochs",
        )
        need(
            isinstance(self.learning_starts, int) and self.learning_starts >= 0,
            f"learning_starts must be an integer >= 0, got {self.learning_starts!r}",
        )
        for name in ("actor_lr", "critic_lr", "temperature"):
            value = getattr(self, name)
            need(is_num(value) and value > 0, f"{name} must be a number > 0, got {value!r}")
        for name in ("max_grad_norm", "logit_reg", "bc_lr"):
            value = getattr(self, name)
            need(is_num(value) and value >= 0, f"{name} must be a number >= 0, got {value!r}")
        for name in ("gamma", "tau", "eps_start", "eps_end"):
            value = getattr(self, name)
            need(is_num(value) and 0 <= value <= 1, f"{name} must be in [0, 1], got {value!r}")
        need(
            self.batch_size <= self.buffer_size,
            f"batch_size {self.batch_size} exceeds buffer_size {self.buffer_size}",
        )


# ---------------------------------------------------------------------- pure functions
def gumbel_noise(shape: torch.Size, generator: torch.Generator | None = None) -> Tensor:
    """Standard Gumbel samples ``-log(-log U)``, U uniform in (0, 1)."""
    u = torch.rand(shape, generator=generator).clamp(1e-10, 1.0 - 1e-7)
    return -torch.log(-torch.log(u))


def gumbel_softmax(
    logits: Tensor, temperature: float, generator: torch.Generator | None = None
) -> Tensor:
    """Soft Gumbel-softmax sample ``softmax((logits + g) / temperature)`` over the last dim.
    Masked logits (``MASKED_LOGIT``) get probability 0."""
    return torch.softmax((logits + gumbel_noise(logits.shape, generator)) / temperature, -1)


def to_index(scores: Tensor) -> Tensor:
    """The discrete action of a continuous output: argmax over the last dim (at evaluation
    on the logits, in training on a Gumbel-softmax sample, which makes it a Gumbel-max
    sample of the softmax policy)."""
    return scores.argmax(-1)


def epsilon(env_steps: int, cfg: MADDPGConfig) -> float:
    """Exploration probability after ``env_steps``: linear from ``eps_start`` to ``eps_end``
    over ``eps_decay_steps``, then ``eps_end``."""
    frac = min(1.0, env_steps / cfg.eps_decay_steps)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def explore(
    logits: Tensor, amask: Tensor, eps: float, generator: torch.Generator | None = None
) -> Tensor:
    """Training actions ``[...]``: a Gumbel-max sample of the actor's output, replaced by a
    uniformly random legal action with probability ``eps`` (per agent)."""
    sample = to_index(logits + gumbel_noise(logits.shape, generator))
    flat = amask.reshape(-1, amask.shape[-1]).float()
    uniform = torch.multinomial(flat, 1, generator=generator).reshape(sample.shape)
    pick = torch.rand(sample.shape, generator=generator) < eps
    return torch.where(pick, uniform, sample)


def action_embedding(probs: Tensor, tasks: Tensor, free: Tensor) -> Tensor:
    """Critic input of each agent's action: ``[free, free * p_idle, free * sum_k p_k
    tasks_k]`` ``[B, N, 7]`` from action probabilities ``probs`` [B, N, K_pad+1] (one-hot
    for a taken action), the slots' task features ``tasks`` [B, N, K_pad, 5] and ``free``
    [B, N]. For a one-hot action it is the chosen task's own features (absolute position,
    deadline, service time), so it means the same thing whatever slot the task sits in; a
    committed agent's action is ignored by the env, so it embeds as zeros."""
    f = free.to(probs.dtype).unsqueeze(-1)  # [B, N, 1]
    task = torch.einsum("bnk,bnkf->bnf", probs[..., 1:], tasks)  # [B, N, 5]
    return torch.cat([f, f * probs[..., :1], f * task], -1)


def critic_loss(
    q: Tensor, rewards: Tensor, dones: Tensor, q_next: Tensor, gamma: float
) -> dict[str, Tensor]:
    """``loss_value`` = E[(Q_i - y_i)^2] over every agent, with the TD target
    ``y_i = r_i + gamma (1 - done) Q'_i(s', mu'(o'))`` (``q_next`` from the target nets)."""
    target = rewards + gamma * (1.0 - dones.to(q.dtype)).unsqueeze(-1) * q_next.detach()
    return {
        "loss_value": ((q - target) ** 2).mean(),
        "q_mean": q.detach().mean(),
        "explained_variance": torch.tensor(explained_variance(q.detach(), target)),
    }


def actor_loss(q_pi: Tensor, logits: Tensor, amask: Tensor, logit_reg: float) -> dict[str, Tensor]:
    """``loss_policy`` = -E[Q_i(s, a_1..mu_i(o_i)..a_N)] over R rows, one deciding agent i
    each (``q_pi`` [R], see :func:`actor_terms`), and ``loss_logit_reg`` = ``logit_reg`` *
    mean square of their legal logits (``logits``, ``amask`` [R, K+1]); diagnostic
    ``entropy`` of the softmax policy on those rows."""
    legal = logits.masked_fill(~amask, 0.0)
    logp = torch.log_softmax(logits, -1)
    ent = -(logp.exp() * logp).sum(-1)  # [R]
    rows = max(q_pi.shape[0], 1)
    return {
        "loss_policy": -q_pi.sum() / rows,
        "loss_logit_reg": logit_reg * (legal**2).sum() / amask.sum().clamp_min(1),
        "entropy": (ent.sum() / rows).detach(),
    }


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging ``theta' <- tau theta + (1 - tau) theta'`` (buffers copied)."""
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, tau)
    for t, s in zip(target.buffers(), source.buffers(), strict=True):
        t.copy_(s)


def decision_mask(free: Tensor, amask: Tensor) -> Tensor:
    """Agents that choose: free and with more than one legal action (as in PPO)."""
    return free & (amask.sum(-1) > 1)


def pick_deciders(decision: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """One-hot ``[B, N]`` of one deciding agent per row, uniformly at random (all False in
    a row without a decision)."""
    score = torch.rand(decision.shape, generator=generator).masked_fill(~decision, -1.0)
    pick = F.one_hot(score.argmax(-1), decision.shape[-1]).bool()
    return pick & decision.any(-1, keepdim=True)


# ---------------------------------------------------------------------- replay buffer
class ReplayBuffer:
    """Preallocated ring buffer of joint transitions (all N agents of one env step).

    Fields (``C`` = capacity): ``local`` [C, N, D] zero-padded local inputs, ``amask``
    [C, N, K_pad+1], ``free`` [C, N], ``state`` [C, S] zero-padded global state, ``action``
    [C, N], ``reward`` [C, N], ``done`` [C], and ``next_local``, ``next_amask``,
    ``next_free``, ``next_state``. :meth:`add` writes a batch of E rows at the write
    position and wraps around, overwriting the oldest.

    :meth:`mark` starts a journal of what later :meth:`add` calls overwrite, and
    :meth:`rollback` undoes them: an interrupted iteration's transitions are taken out
    again, so the buffer written beside the checkpoint is the checkpoint's."""

    FIELDS = ("local", "amask", "free", "state", "action", "reward", "done")
    NEXT = ("local", "amask", "free", "state")

    def __init__(
        self, capacity: int, num_agents: int, local_dim: int, k_pad: int, state_dim: int
    ) -> None:
        if not isinstance(capacity, int) or capacity <= 0:
            raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
        c, n = capacity, num_agents
        shapes: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
            "local": ((c, n, local_dim), torch.float32),
            "amask": ((c, n, k_pad + 1), torch.bool),
            "free": ((c, n), torch.bool),
            "state": ((c, state_dim), torch.float32),
            "action": ((c, n), torch.long),
            "reward": ((c, n), torch.float32),
            "done": ((c,), torch.bool),
        }
        for key in self.NEXT:
            shapes[f"next_{key}"] = shapes[key]
        self.data = {k: torch.zeros(shape, dtype=dt) for k, (shape, dt) in shapes.items()}
        self.capacity = capacity
        self.pos = 0  # next row to write
        self.size = 0  # rows holding data
        self._journal: tuple[int, int, list[tuple[Tensor, dict[str, Tensor]]]] | None = None

    def mark(self) -> None:
        """Remember the buffer as it is now (:meth:`rollback` returns to it)."""
        self._journal = (self.pos, self.size, [])

    def rollback(self) -> None:
        """Undo every :meth:`add` since :meth:`mark` (no-op without a mark)."""
        if self._journal is None:
            return
        pos, size, undo = self._journal
        for rows, old in reversed(undo):
            for key, value in old.items():
                self.data[key][rows] = value
        self.pos, self.size, self._journal = pos, size, None

    def __len__(self) -> int:
        return self.size

    def add(self, batch: dict[str, Tensor]) -> None:
        """Append E joint transitions (every field ``[E, ...]``), wrapping around."""
        missing = set(self.data) - set(batch)
        if missing:
            raise ValueError(f"replay batch lacks {sorted(missing)}")
        e = batch["done"].shape[0]
        if e > self.capacity:
            raise ValueError(f"batch of {e} rows exceeds the capacity {self.capacity}")
        rows = (self.pos + torch.arange(e)) % self.capacity
        for key, store in self.data.items():
            value = batch[key]
            if tuple(value.shape) != (e, *store.shape[1:]):
                raise ValueError(
                    f"replay field {key}: expected shape {[e, *store.shape[1:]]}, "
                    f"got {list(value.shape)}"
                )
        if self._journal is not None:  # keep the rows about to be overwritten
            filled = rows[rows < self.size]
            old = {k: v[filled].clone() for k, v in self.data.items()}
            self._journal[2].append((filled, old))
        for key, store in self.data.items():
            store[rows] = batch[key].to(store.dtype)
        self.pos = (self.pos + e) % self.capacity
        self.size = min(self.size + e, self.capacity)

    def sample(
        self, batch_size: int, generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """``batch_size`` rows drawn uniformly with replacement from the filled part."""
        if self.size == 0:
            raise RuntimeError("sample from an empty replay buffer")
        idx = torch.randint(self.size, (batch_size,), generator=generator)
        return {k: v.index_select(0, idx) for k, v in self.data.items()}  # one copy a row

    def state_dict(self) -> dict[str, Any]:
        """The filled rows and the write position (for exact resume)."""
        return {
            "capacity": self.capacity,
            "pos": self.pos,
            "size": self.size,
            # a full buffer is saved as it is; a partial one as a (smaller) copy
            "data": {
                k: v if self.size == self.capacity else v[: self.size].clone()
                for k, v in self.data.items()
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"replay buffer was saved with capacity {state['capacity']}, not {self.capacity}"
            )
        size = int(state["size"])
        for key, store in self.data.items():
            store[:size] = state["data"][key]
        self.pos, self.size = int(state["pos"]), size


# ---------------------------------------------------------------------- the update
def critic_terms(
    batch: dict[str, Tensor],
    critic: nn.Module,
    target_actor: nn.Module,
    target_critic: nn.Module,
    k_pad: int,
    gamma: float,
    team_q: bool = False,
) -> dict[str, Tensor]:
    """Critic loss on a replay ``batch`` (:meth:`ReplayBuffer.sample`): TD targets from the
    target actor's argmax (one-hot) actions at s' and the target critic; with ``team_q``
    every agent's target reward is the team's mean reward of the step."""
    with torch.no_grad():
        next_logits = target_actor.padded_logits(batch["next_local"], batch["next_amask"])
        next_onehot = F.one_hot(to_index(next_logits), k_pad + 1).float()
        next_emb = action_embedding(
            next_onehot, slot_task_features(batch["next_local"], k_pad), batch["next_free"]
        )
        q_next = target_critic(batch["next_state"], next_emb)  # [B, N]
    taken = F.one_hot(batch["action"], k_pad + 1).float()  # [B, N, K+1]
    tasks = slot_task_features(batch["local"], k_pad)
    q = critic(batch["state"], action_embedding(taken, tasks, batch["free"]))  # [B, N]
    reward = batch["reward"]  # [B, N]
    if team_q:
        reward = reward.mean(-1, keepdim=True).expand_as(reward)
    return critic_loss(q, reward, batch["done"], q_next, gamma)


def actor_terms(
    batch: dict[str, Tensor],
    actor: nn.Module,
    critic: nn.Module,
    k_pad: int,
    cfg: MADDPGConfig,
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """Actor loss on a replay ``batch``: for each joint transition one deciding agent i is
    drawn; its action is replaced by the current actor's soft Gumbel-softmax sample, the
    others keep their replayed actions, and the loss is -Q_i (MADDPG's per-agent policy
    gradient, with parameters shared by the agents). Rows without a decision add nothing;
    the actor and the critic's per-agent part run on the drawn agents only."""
    free, amask = batch["free"], batch["amask"]
    chosen = pick_deciders(decision_mask(free, amask), generator)  # [B, N]
    b_idx, a_idx = chosen.nonzero(as_tuple=True)  # [R] each
    logits = actor.padded_logits(batch["local"][b_idx, a_idx], amask[b_idx, a_idx])  # [R, K+1]
    soft = gumbel_softmax(logits, cfg.temperature, generator)  # [R, K+1]
    mixed = F.one_hot(batch["action"][b_idx], k_pad + 1).float()  # [R, N, K+1] replayed
    mixed = mixed.index_put((torch.arange(len(b_idx)), a_idx), soft)
    tasks = slot_task_features(batch["local"][b_idx], k_pad)  # [R, N, K_pad, 5]
    emb = action_embedding(mixed, tasks, free[b_idx])  # [R, N, 7]
    q_pi = critic(batch["state"][b_idx], emb, agent=a_idx)  # [R]
    terms = actor_loss(q_pi, logits, amask[b_idx, a_idx], cfg.logit_reg)
    terms["decision_fraction"] = chosen.any(-1).float().mean()
    return terms


def _check_finite(terms: dict[str, Tensor], where: str) -> None:
    for key, value in terms.items():
        if not bool(torch.isfinite(value).all()):
            name = key.replace("loss_", "loss/")
            raise NonFiniteError(f"{name} is {float(value.detach())} {where}")


def maddpg_step(
    batch: dict[str, Tensor],
    nets: dict[str, nn.Module],
    optims: dict[str, torch.optim.Optimizer],
    k_pad: int,
    cfg: MADDPGConfig,
    generator: torch.Generator | None = None,
    actor_step: bool = True,
) -> dict[str, float]:
    """One gradient step: critic (then, with ``actor_step``) actor, gradient-norm clipping,
    Polyak update of both targets. ``nets``: ``actor``, ``critic``, ``target_actor``,
    ``target_critic``; ``optims``: ``actor``, ``critic``. Raises
    :class:`~.ppo.NonFiniteError` before a step that would use a non-finite loss or
    gradient norm."""
    actor, critic = nets["actor"], nets["critic"]
    out: dict[str, Tensor] = {}
    c_terms = critic_terms(batch, critic, nets["target_actor"], nets["target_critic"], k_pad,
                           cfg.gamma, cfg.team_q)  # fmt: skip
    _check_finite(c_terms, "in a critic step")
    optims["critic"].zero_grad(set_to_none=True)
    c_terms["loss_value"].backward()
    if cfg.max_grad_norm > 0:
        c_terms["grad_norm_critic"] = nn.utils.clip_grad_norm_(
            critic.parameters(), cfg.max_grad_norm
        )
        _check_finite(c_terms, "in a critic step")
    optims["critic"].step()
    out.update(c_terms)
    if actor_step:  # the imitation phase fits the actor to its teacher instead
        a_terms = actor_terms(batch, actor, critic, k_pad, cfg, generator)
        _check_finite(a_terms, "in an actor step")
        if bool(a_terms["decision_fraction"] > 0):
            optims["actor"].zero_grad(set_to_none=True)
            (a_terms["loss_policy"] + a_terms["loss_logit_reg"]).backward()
            if cfg.max_grad_norm > 0:
                a_terms["grad_norm_actor"] = nn.utils.clip_grad_norm_(
                    actor.parameters(), cfg.max_grad_norm
                )
                _check_finite(a_terms, "in an actor step")
            optims["actor"].step()
        critic.zero_grad(set_to_none=True)  # the actor loss left gradients in the critic
        out.update(a_terms)
    soft_update(nets["target_actor"], actor, cfg.tau)
    soft_update(nets["target_critic"], critic, cfg.tau)
    return {k: float(v.detach()) for k, v in out.items()}

"""PPO for a shared recurrent actor and a centralised per-agent critic (paper eq. 25-30).

The losses are pure tensor functions returning dicts of ``loss_*`` terms and diagnostics;
:func:`ppo_update` runs the epochs and minibatches over a :class:`~.buffers.Rollout`.
Nothing here knows which networks it trains: the actor is any module with
``forward(obs, state, reset) -> (logits [B, N, K+1], state, extras)`` and the critic any
module with ``forward(obs) -> values [B, N]`` (STA-GRL and MAPPO differ only in the models
passed in). Choices and differences from MAPPO's defaults: docs/training-notes.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stagrl.algorithms.buffers import Rollout
from stagrl.algorithms.decisions import DecisionRollout
from stagrl.algorithms.gae import gae, smdp_gae
from stagrl.algorithms.value_norm import ValueNormalizer
from stagrl.models.stgga_packed import replay_logits
from stagrl.utils import ConfigBase, doc_field, is_num


@dataclass(frozen=True)
class PPOConfig(ConfigBase):
    """PPO hyper-parameters; defaults start from official MAPPO (changes are listed in
    docs/training-notes.md)."""

    num_envs: int = doc_field(
        "envs E rolled out side by side; one iteration = E episodes", default=64
    )
    lr: float = doc_field("actor Adam learning rate", default=5e-4)
    critic_lr: float = doc_field("critic Adam learning rate", default=5e-4)
    lr_anneal_steps: int = doc_field(
        "env-steps over which both learning rates fall linearly to 0 (as CleanRL's anneal, "
        "but fixed in env-steps, so --minutes runs and resumes follow one schedule); "
        "0 = constant rates",
        default=0,
    )
    adam_eps: float = doc_field("Adam epsilon", default=1e-5)
    clip: float = doc_field("surrogate clip epsilon (eq. 25)", default=0.2)
    entropy_coef: float = doc_field("entropy bonus c1 (eq. 29)", default=0.01)
    grad_penalty_coef: float = doc_field(
        "critic gradient penalty c2 (eq. 30); 0 disables it", default=1e-4
    )
    gamma: float = doc_field("discount gamma", default=0.99)
    gae_lambda: float = doc_field("GAE lambda (eq. 26)", default=0.95)
    epochs: int = doc_field("passes over each rollout", default=4)
    critic_epochs: int = doc_field(
        "passes of the critic over each rollout, the first ones of the epochs (0 = epochs)",
        default=0,
    )
    num_minibatches: int = doc_field(
        "minibatches per epoch (of decisions and of graphs; of data chunks for 'step')", default=4
    )
    chunk_length: int = doc_field("recurrent data chunk length L (steps)", default=10)
    max_grad_norm: float = doc_field("gradient-norm clip per network; 0 disables it", default=10.0)
    value_norm: bool = doc_field("normalise value targets by running return mean/std", default=True)
    advantage_norm: bool = doc_field("normalise advantages over the decision steps", default=True)
    engine: str = doc_field(
        "'decision': store and replay decision points only, GAE per decision with rewards "
        "between decisions discounted per second (semi-MDP, ours); 'step': every agent-step, "
        "per-step GAE (eq. 26-27 as written) and chunked recurrent replay",
        default="decision",
    )
    grad_penalty_graphs: int = doc_field(
        "decision engine: graphs per minibatch the eq. 30 penalty is computed on (a random "
        "subset; 0 = every graph of the minibatch)",
        default=16,
    )
    bc_teacher: str = doc_field(
        "decision engine: a local allocator to imitate first (e.g. 'least-slack'; '' = "
        "none): behaviour cloning with DAgger mixing, then PPO (ours)",
        default="",
    )
    bc_iterations: int = doc_field(
        "iterations of the imitation phase before PPO (with bc_teacher)", default=0
    )
    bc_relayed: bool = doc_field(
        "the teacher may take relayed slots (ScenarioConfig.relay_hops); False: they are "
        "hidden from it, as from the least-slack prior (ours)",
        default=True,
    )

    def __post_init__(self) -> None:
        need = self.need
        self.need_positive_ints("num_envs", "epochs", "num_minibatches", "chunk_length")
        self.need_imitation()
        need(
            not self.bc_teacher or self.engine == "decision",
            "the imitation phase (bc_teacher) needs engine='decision'",
        )
        need(self.engine in ENGINES, f"engine must be one of {ENGINES}, got {self.engine!r}")
        need(
            isinstance(self.grad_penalty_graphs, int)
            and not isinstance(self.grad_penalty_graphs, bool)
            and self.grad_penalty_graphs >= 0,
            f"grad_penalty_graphs must be an integer >= 0, got {self.grad_penalty_graphs!r}",
        )
        need(
            isinstance(self.lr_anneal_steps, int)
            and not isinstance(self.lr_anneal_steps, bool)
            and self.lr_anneal_steps >= 0,
            f"lr_anneal_steps must be an integer >= 0, got {self.lr_anneal_steps!r}",
        )
        need(
            isinstance(self.critic_epochs, int)
            and not isinstance(self.critic_epochs, bool)
            and 0 <= self.critic_epochs <= self.epochs,
            f"critic_epochs must be an integer in [0, epochs={self.epochs}], "
            f"got {self.critic_epochs!r}",
        )
        for name in ("lr", "critic_lr", "adam_eps", "clip"):
            value = getattr(self, name)
            need(is_num(value) and value > 0, f"{name} must be a number > 0, got {value!r}")
        for name in ("entropy_coef", "grad_penalty_coef", "max_grad_norm"):
            value = getattr(self, name)
            need(is_num(value) and value >= 0, f"{name} must be a number >= 0, got {value!r}")
        need(
            is_num(self.gamma) and 0 <= self.gamma <= 1,
            f"gamma must be in [0, 1], got {self.gamma!r}",
        )
        need(
            is_num(self.gae_lambda) and 0 <= self.gae_lambda <= 1,
            f"gae_lambda must be in [0, 1], got {self.gae_lambda!r}",
        )
        self.need_bools("value_norm", "advantage_norm")


ENGINES = ("decision", "step")


def critic_epochs(cfg: PPOConfig) -> int:
    """Epochs in which the critic takes its steps (the first ones)."""
    return cfg.critic_epochs or cfg.epochs


class NonFiniteError(ValueError):
    """A loss or a parameter became NaN or infinite: training cannot go on."""


# ---------------------------------------------------------------------- pure loss functions
def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` over the entries where ``mask`` (broadcast to ``x``) is true; 0 if none."""
    mask = mask.to(x.dtype).expand_as(x)
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def log_prob_entropy(logits: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
    """Log-probability of ``actions [...]`` and entropy (eq. 28) of the categorical with
    ``logits [..., K+1]``. Masked logits (a large negative finite value) have probability 0
    and add nothing to the entropy."""
    logp_all = torch.log_softmax(logits, -1)  # [..., K+1]
    logp = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # [...]
    entropy = -(logp_all.exp() * logp_all).sum(-1)  # [...]
    return logp, entropy


def policy_loss(
    logp: Tensor,
    old_logp: Tensor,
    advantages: Tensor,
    entropy: Tensor,
    mask: Tensor,
    clip: float,
    entropy_coef: float,
) -> dict[str, Tensor]:
    """Actor loss of eq. 29 (to minimise) over the steps where ``mask`` is true.

    ``loss_policy`` = -E[min(r A, clip(r, 1-eps, 1+eps) A)] (eq. 25, r = pi/pi_old) and
    ``loss_entropy`` = -c1 E[H] (eq. 28); diagnostics ``entropy``, ``approx_kl``
    (E[(r - 1) - log r]) and ``clip_fraction`` (share of steps with |r - 1| > eps)."""
    log_ratio = logp - old_logp
    ratio = log_ratio.exp()
    surr = torch.min(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip) * advantages)
    ent = masked_mean(entropy, mask)
    with torch.no_grad():
        approx_kl = masked_mean((ratio - 1.0) - log_ratio, mask)
        clip_fraction = masked_mean(((ratio - 1.0).abs() > clip).to(ratio.dtype), mask)
    return {
        "loss_policy": -masked_mean(surr, mask),  # eq. 25
        "loss_entropy": -entropy_coef * ent,  # eq. 29
        "entropy": ent.detach(),
        "approx_kl": approx_kl,
        "clip_fraction": clip_fraction,
    }


def value_loss(values: Tensor, targets: Tensor, mask: Tensor) -> dict[str, Tensor]:
    """First term of eq. 30: ``loss_value`` = E[(V - R)^2] over ``mask``."""
    return {"loss_value": masked_mean((values - targets) ** 2, mask)}


def gradient_penalty(mean_value: Tensor, params: Iterable[nn.Parameter], coef: float) -> Tensor:
    """Second term of eq. 30: ``coef * ||grad_phi mean V_phi||^2``, the squared norm of the
    gradient of the minibatch-mean value with respect to the critic parameters phi, kept
    differentiable (``create_graph``) so that it is minimised as well."""
    params = [p for p in params if p.requires_grad]
    if coef == 0 or not params:
        return mean_value.new_zeros(())
    grads = torch.autograd.grad(mean_value, params, create_graph=True, allow_unused=True)
    sq = [g.pow(2).sum() for g in grads if g is not None]
    return coef * torch.stack(sq).sum()


def explained_variance(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> float:
    """1 - Var[target - pred] / Var[target] over ``mask`` (NaN when Var[target] is 0)."""
    if mask is not None:
        m = mask.expand_as(target)
        pred, target = pred[m], target[m]
    var = target.double().var(unbiased=False) if target.numel() else torch.tensor(0.0)
    if target.numel() == 0 or float(var) == 0.0:
        return math.nan
    return float(1.0 - (target - pred).double().var(unbiased=False) / var)


# ---------------------------------------------------------------------- the update
def _check_finite(stats: dict[str, Tensor], where: str) -> None:
    for key, value in stats.items():
        if not bool(torch.isfinite(value).all()):
            name = key.replace("loss_", "loss/")
            raise NonFiniteError(f"{name} is {float(value.detach())} {where}")


def check_parameters(modules: dict[str, nn.Module], where: str = "") -> None:
    """``NonFiniteError`` naming the first parameter that holds a NaN or an infinity."""
    for name, module in modules.items():
        for pname, p in module.named_parameters():
            if not bool(torch.isfinite(p).all()):
                raise NonFiniteError(f"parameter {name}.{pname} is not finite{where}")


class Means:
    """Running means of an update's scalar loss terms and diagnostics."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, terms: dict[str, Tensor]) -> None:
        for key, value in terms.items():
            self.sums[key] = self.sums.get(key, 0.0) + float(value.detach())
            self.counts[key] = self.counts.get(key, 0) + 1

    def result(self) -> dict[str, float]:
        return {key: value / self.counts[key] for key, value in self.sums.items()}


def ppo_update(
    rollout: Rollout,
    actor: nn.Module,
    critic: nn.Module,
    actor_optim: torch.optim.Optimizer,
    critic_optim: torch.optim.Optimizer,
    value_norm: ValueNormalizer,
    generator: torch.Generator,
    cfg: PPOConfig,
) -> dict[str, float]:
    """``cfg.epochs`` passes over the rollout in ``cfg.num_minibatches`` minibatches of data
    chunks. Needs ``rollout.advantages`` and ``rollout.returns`` (see :func:`prepare`).
    Each chunk is replayed from its stored actor state, with ``reset`` at episode starts.
    Returns the minibatch means of the loss terms and diagnostics. Raises
    :class:`NonFiniteError` before any optimiser step that would use a non-finite loss."""
    means = Means()
    actor.train()
    critic.train()
    for epoch in range(cfg.epochs):
        for mb in rollout.minibatches(cfg.num_minibatches, generator):
            # -- actor: replay each deciding agent's chunk from its start state (eq. 25, 28, 29)
            rows = mb.actor_rows()
            state = rows.states
            logps, ents = [], []
            for t in range(rows.actions.shape[0]):
                obs_t = {k: v[t] for k, v in rows.obs.items()}  # [R, 1, ...]
                logits, state, _ = actor(obs_t, state, rows.resets[t])  # [R, 1, K+1]
                logp_t, ent_t = log_prob_entropy(logits, rows.actions[t])  # [R, 1]
                logps.append(logp_t)
                ents.append(ent_t)
            decides = bool(rows.decision.any())
            if decides:
                logp, ent = torch.stack(logps), torch.stack(ents)  # [L', R, 1]
            else:  # no decision in this minibatch: no actor terms, no actor step
                logp = ent = rows.logp
            actor_terms = policy_loss(
                logp, rows.logp, rows.advantages, ent, rows.decision, cfg.clip, cfg.entropy_coef
            )

            # -- critic: every valid step of every agent, targets normalised (eq. 30)
            steps, critic_terms = [], {}
            if epoch < critic_epochs(cfg):
                length, b = mb.actions.shape[:2]
                values = critic(mb.critic_obs()).reshape(length, b, -1)  # [L, B, N]
                valid = mb.valid.unsqueeze(-1)  # [L, B, 1]
                critic_terms = value_loss(values, value_norm.normalize(mb.returns), valid)
                critic_terms["loss_grad_penalty"] = gradient_penalty(
                    masked_mean(values, valid), critic.parameters(), cfg.grad_penalty_coef
                )
            terms = {**actor_terms, **critic_terms}
            _check_finite(terms, f"in epoch {epoch + 1}")

            if critic_terms:
                steps.append((critic, critic_optim, "critic"))
                critic_optim.zero_grad(set_to_none=True)
                (critic_terms["loss_value"] + critic_terms["loss_grad_penalty"]).backward()
            if decides:
                steps.append((actor, actor_optim, "actor"))
                actor_optim.zero_grad(set_to_none=True)
                (actor_terms["loss_policy"] + actor_terms["loss_entropy"]).backward()
            if cfg.max_grad_norm > 0:
                norms = {
                    f"grad_norm_{name}": nn.utils.clip_grad_norm_(
                        net.parameters(), cfg.max_grad_norm
                    )
                    for net, _, name in steps
                }
                _check_finite(norms, f"in epoch {epoch + 1}")
                terms.update(norms)
            for _, optim, _ in steps:
                optim.step()
            means.add(terms)
    return means.result()


def prepare(rollout: Rollout, value_norm: ValueNormalizer, cfg: PPOConfig) -> dict[str, float]:
    """GAE (eq. 26-27) per agent over all steps, then value-normaliser update and advantage
    normalisation over the decision steps. Fills ``rollout.advantages`` / ``returns``."""
    advantages, returns = gae(
        rollout.rewards, rollout.values, rollout.dones, cfg.gamma, cfg.gae_lambda
    )  # [T, E, N] each
    value_norm.update(returns)
    decision = rollout.decision
    if cfg.advantage_norm and bool(decision.any()):
        mean = advantages[decision].mean()
        std = advantages[decision].std(unbiased=False)
        advantages = (advantages - mean) / (std + 1e-8)
    rollout.advantages, rollout.returns = advantages, returns
    return {
        "explained_variance": explained_variance(rollout.values[:-1], returns),
        "decision_fraction": float(decision.float().mean()),
    }


# ---------------------------------------------------------------------- the decision engine
def prepare_decisions(
    rollout: DecisionRollout, value_norm: ValueNormalizer, cfg: PPOConfig
) -> dict[str, float]:
    """GAE per decision (:func:`~.gae.smdp_gae`), value-normaliser update and advantage
    normalisation over the decisions. Fills ``rollout.advantages``, ``returns`` and
    ``graph_returns``."""
    values = rollout.dense(rollout.values.double())  # [T, E, N]
    decision = rollout.dense(torch.ones_like(rollout.actions, dtype=torch.bool))
    adv_all, ret_all = smdp_gae(
        rollout.rewards, values, decision, rollout.dones, cfg.gamma, cfg.gae_lambda
    )  # [T, E, N] each
    at = (rollout.step, rollout.env, rollout.agent)
    advantages = adv_all[at].to(rollout.values.dtype)  # [D]
    returns = ret_all[at].to(rollout.values.dtype)  # [D]
    value_norm.update(returns)
    ev = explained_variance(rollout.values, returns)
    if cfg.advantage_norm and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std(unbiased=False) + 1e-8)
    rollout.advantages, rollout.returns = advantages, returns
    graph_returns = rollout.values.new_zeros(rollout.graph_decides.shape)  # [G, N]
    graph_returns[rollout.graph, rollout.agent] = returns
    rollout.graph_returns = graph_returns
    t, e, n = rollout.rewards.shape
    return {"explained_variance": ev, "decision_fraction": rollout.num_decisions / (t * e * n)}


def values_at(critic: nn.Module, obs: dict[str, Tensor], rows: Tensor) -> Tensor:
    """``critic(obs)[rows]`` (``rows`` [B, N] bool): the values ``[R]`` of those agents, from
    the critic's ``values_at`` where it has one (it then runs its head on them only)."""
    if hasattr(critic, "values_at"):
        return critic.values_at(obs, rows)
    return critic(obs)[rows]


def adam_step(
    net: nn.Module, optim: torch.optim.Optimizer, loss: Tensor, max_grad_norm: float, where: str
) -> Tensor | None:
    """One optimiser step on ``loss``: backward, gradient-norm clip at ``max_grad_norm``
    (0: none; a non-finite norm raises :class:`NonFiniteError` before the step), step.
    Returns the norm before clipping (None without clipping)."""
    optim.zero_grad(set_to_none=True)
    loss.backward()
    norm = None
    if max_grad_norm > 0:
        norm = nn.utils.clip_grad_norm_(net.parameters(), max_grad_norm)
        _check_finite({"grad_norm": norm}, where)
    optim.step()
    return norm


def decision_update(
    rollout: DecisionRollout,
    actor: nn.Module,
    critic: nn.Module,
    actor_optim: torch.optim.Optimizer,
    critic_optim: torch.optim.Optimizer,
    value_norm: ValueNormalizer,
    generator: torch.Generator,
    cfg: PPOConfig,
) -> dict[str, float]:
    """``cfg.epochs`` passes; each pass splits the decisions (actor) and the graphs (critic)
    into ``cfg.num_minibatches`` shuffled parts and takes one Adam step per part and network.
    The actor replays each decision as one step from its stored state (the log-probabilities
    equal the rollout's; gradients do not flow into earlier steps). The critic's value loss
    (eq. 30, first term) is over the deciding agents of each graph; the gradient penalty
    (second term) over a random subset of ``cfg.grad_penalty_graphs`` graphs of the part.
    Returns the means of the loss terms and diagnostics; raises :class:`NonFiniteError`
    before any step that would use a non-finite loss."""
    means = Means()
    record = means.add
    actor.train()
    critic.train()

    def step(net: nn.Module, optim: torch.optim.Optimizer, loss: Tensor, name: str, epoch: int):
        norm = adam_step(net, optim, loss, cfg.max_grad_norm, f"in epoch {epoch + 1}")
        if norm is not None:
            record({f"grad_norm_{name}": norm})

    for epoch in range(cfg.epochs):
        # -- actor: one replayed step per decision (eq. 25, 28, 29)
        for obs, states, resets, idx in rollout.actor_minibatches(cfg.num_minibatches, generator):
            logits = replay_logits(actor, obs, states, resets)  # [B, 1, K+1]
            logp, ent = log_prob_entropy(logits, rollout.actions[idx].unsqueeze(1))  # [B, 1]
            ones = torch.ones_like(logp, dtype=torch.bool)
            terms = policy_loss(
                logp, rollout.logp[idx].unsqueeze(1), rollout.advantages[idx].unsqueeze(1),
                ent, ones, cfg.clip, cfg.entropy_coef,
            )  # fmt: skip
            _check_finite(terms, f"in epoch {epoch + 1}")
            step(actor, actor_optim, terms["loss_policy"] + terms["loss_entropy"], "actor", epoch)
            record(terms)
        # -- critic: the deciding agents of each graph, targets normalised (eq. 30)
        if epoch >= critic_epochs(cfg):
            continue
        for chunks, idx in rollout.critic_minibatches(cfg.num_minibatches, generator):
            decides = rollout.graph_decides[idx]  # [B, N]
            # the deciding agents' values [D'], graph by graph in idx order
            parts = decides.split([len(obs["agent"]) for obs in chunks])
            values = torch.cat(
                [values_at(critic, o, m) for o, m in zip(chunks, parts, strict=True)]
            )
            returns = value_norm.normalize(rollout.graph_returns[idx][decides])  # [D']
            every = torch.ones_like(values, dtype=torch.bool)
            terms = value_loss(values, returns, every)
            sub = cfg.grad_penalty_graphs
            if cfg.grad_penalty_coef > 0 and 0 < sub < idx.numel():
                # a random subset of the part (idx is in size order: draw positions)
                pick = torch.randperm(idx.numel(), generator=generator)[:sub]
                few = rollout.graph_obs_at(idx[pick])
                penalty_values = values_at(critic, few, decides[pick])
            else:
                penalty_values = values
            terms["loss_grad_penalty"] = gradient_penalty(
                masked_mean(penalty_values, torch.ones_like(penalty_values, dtype=torch.bool)),
                critic.parameters(), cfg.grad_penalty_coef,
            )  # fmt: skip
            _check_finite(terms, f"in epoch {epoch + 1}")
            step(critic, critic_optim, terms["loss_value"] + terms["loss_grad_penalty"], "critic",
                 epoch)  # fmt: skip
            record(terms)
    return means.result()

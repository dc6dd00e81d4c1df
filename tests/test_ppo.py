"""PPO losses on hand-computed numbers, the value normaliser, rollout storage and chunked
recurrent replay (paper eq. 25-30)."""

import math

import pytest
import torch
from torch import nn

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.algorithms import (
    NonFiniteError,
    PPOConfig,
    ValueNormalizer,
    log_prob_entropy,
    pad_stack,
    policy_loss,
    ppo_update,
    prepare,
    value_loss,
)
from stagrl.algorithms.ppo import (
    decision_update,
    explained_variance,
    gradient_penalty,
    masked_mean,
    prepare_decisions,
)
from stagrl.experiments.train import Learner, collect, collect_decisions
from stagrl.models import MASKED_LOGIT, make_actor, make_critic
from stagrl.models.tac_critic import dense_propagation

BUSY = ScenarioConfig(
    num_agents=4, arrival_rate=1.0, horizon=23, service_min=3.0, service_max=6.0,
    deadline_min=10.0, deadline_max=20.0, rate_profile="constant",
)  # fmt: skip


# ----------------------------------------------------------------- pure losses
def test_policy_loss_hand_computed() -> None:
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.7, 3.0])
    adv = torch.tensor([1.0, 1.0, -2.0, -1.0, 100.0])
    old = torch.tensor([-1.0, -2.0, -0.5, -1.5, -1.0])
    logp = old + ratio.log()
    entropy = torch.tensor([0.2, 0.4, 0.6, 0.8, 50.0])
    mask = torch.tensor([True, True, True, True, False])  # the last step is no decision
    out = policy_loss(logp, old, adv, entropy, mask, clip=0.2, entropy_coef=0.1)
    # min(r A, clip(r) A): 1.5 -> 1.2 (clip active); 0.5 -> 0.5 (clip inactive: r A is the
    # smaller); 1.1 * -2 = -2.2 (inside the range); 0.7 -> 0.8 * -1 = -0.8 (clip active)
    surrogate = [1.2, 0.5, -2.2, -0.8]
    assert out["loss_policy"].item() == pytest.approx(-sum(surrogate) / 4, abs=1e-6)
    assert out["entropy"].item() == pytest.approx(0.5, abs=1e-6)
    assert out["loss_entropy"].item() == pytest.approx(-0.05, abs=1e-6)
    assert out["clip_fraction"].item() == pytest.approx(3 / 4)
    kl = [(r - 1) - math.log(r) for r in (1.5, 0.5, 1.1, 0.7)]
    assert out["approx_kl"].item() == pytest.approx(sum(kl) / 4, abs=1e-6)


def test_policy_gradient_only_from_unclipped_decision_steps() -> None:
    old = torch.zeros(4)
    logp = torch.log(torch.tensor([1.5, 0.9, 1.0, 1.0])).requires_grad_()
    adv = torch.tensor([1.0, 1.0, 1.0, 7.0])
    mask = torch.tensor([True, True, True, False])
    out = policy_loss(logp, old, adv, torch.zeros(4), mask, clip=0.2, entropy_coef=0.0)
    out["loss_policy"].backward()
    grad = logp.grad
    assert grad[0] == 0  # clipped (r = 1.5 > 1.2 with A > 0): no gradient
    assert grad[1] == pytest.approx(-0.9 / 3)  # d(-r A / 3)/d log r = -r A / 3
    assert grad[2] == pytest.approx(-1.0 / 3)
    assert grad[3] == 0  # not a decision step


def test_log_prob_entropy_of_masked_categorical() -> None:
    logits = torch.tensor([[0.0, 0.0, MASKED_LOGIT], [1.0, MASKED_LOGIT, MASKED_LOGIT]])
    logp, ent = log_prob_entropy(logits, torch.tensor([1, 0]))
    torch.testing.assert_close(logp, torch.tensor([-math.log(2), 0.0]))
    torch.testing.assert_close(ent, torch.tensor([math.log(2), 0.0]))
    logits = logits.clone().requires_grad_()
    _, ent = log_prob_entropy(logits, torch.tensor([1, 0]))
    ent.sum().backward()
    assert torch.isfinite(logits.grad).all()


def test_value_loss_and_gradient_penalty() -> None:
    values = torch.tensor([1.0, 2.0, 3.0])
    targets = torch.tensor([0.0, 2.0, 100.0])
    mask = torch.tensor([True, True, False])
    assert value_loss(values, targets, mask)["loss_value"].item() == pytest.approx(0.5)
    # V = w x + b: grad of mean V is (mean x, 1), so the penalty is c2 (mean(x)^2 + 1)
    lin = nn.Linear(1, 1)
    x = torch.tensor([[1.0], [2.0], [6.0]])
    pen = gradient_penalty(lin(x).mean(), lin.parameters(), coef=0.5)
    assert pen.item() == pytest.approx(0.5 * (3.0**2 + 1.0))
    # V = (w x)^2: the penalty depends on w and is differentiable (create_graph)
    w = nn.Parameter(torch.tensor([2.0]))
    pen = gradient_penalty(((w * x) ** 2).mean(), [w], coef=1.0)
    mean_x2 = float((x**2).mean())
    assert pen.item() == pytest.approx((2 * 2.0 * mean_x2) ** 2)  # (d/dw mean w^2 x^2)^2
    pen.backward()
    assert w.grad.item() == pytest.approx(2 * (2 * 2.0 * mean_x2) * 2 * mean_x2)
    assert gradient_penalty(lin(x).mean(), lin.parameters(), coef=0.0).item() == 0.0


def test_masked_mean_and_explained_variance() -> None:
    x = torch.tensor([[1.0, 5.0], [3.0, 7.0]])
    assert masked_mean(x, torch.tensor([[True], [True]])).item() == 4.0
    assert masked_mean(x, torch.tensor([True, False])).item() == 2.0
    assert masked_mean(x, torch.zeros(2, 2, dtype=torch.bool)).item() == 0.0
    y = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(y, y) == pytest.approx(1.0)
    assert explained_variance(torch.full((4,), 2.5), y) == pytest.approx(0.0)
    assert math.isnan(explained_variance(y, torch.ones(4)))


def test_value_normalizer_running_stats() -> None:
    gen = torch.Generator().manual_seed(1)
    a, b = torch.randn(50, generator=gen) * 3 + 2, torch.randn(30, generator=gen) - 1
    norm = ValueNormalizer()
    assert norm.normalize(a) is a  # nothing seen yet: identity
    norm.update(a)
    norm.update(b)
    both = torch.cat([a, b]).double()
    assert norm.mean == pytest.approx(float(both.mean()))
    assert norm.var == pytest.approx(float(both.var(unbiased=False)))
    torch.testing.assert_close(norm.denormalize(norm.normalize(a)), a)
    other = ValueNormalizer()
    other.load_state_dict(norm.state_dict())
    torch.testing.assert_close(other.normalize(b), norm.normalize(b))
    off = ValueNormalizer(enabled=False)
    off.update(a)
    assert off.normalize(a) is a


def test_ppo_config_validation() -> None:
    assert PPOConfig().lr == 5e-4 and PPOConfig().clip == 0.2 and PPOConfig().gamma == 0.99
    for bad, match in (
        ({"lr": 0}, "lr must be a number > 0"),
        ({"epochs": 0}, "epochs must be a positive integer"),
        ({"gamma": 1.5}, r"gamma must be in \[0, 1\]"),
        ({"grad_penalty_coef": -1.0}, "grad_penalty_coef must be a number >= 0"),
        ({"value_norm": 1}, "value_norm must be a bool"),
        ({"lr_anneal_steps": -1}, "lr_anneal_steps must be an integer >= 0"),
        ({"lr_anneal_steps": 1.5}, "lr_anneal_steps must be an integer >= 0"),
    ):
        with pytest.raises(ValueError, match=match):
            PPOConfig(**bad)
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['nope'\]"):
        PPOConfig.from_dict({"nope": 1})
    assert PPOConfig.from_dict(PPOConfig(epochs=3).to_dict()) == PPOConfig(epochs=3)


# ----------------------------------------------------------------- storage and replay
def test_pad_stack_fills() -> None:
    out = pad_stack([torch.ones(1, 2), torch.ones(2, 1)])
    assert out.shape == (2, 2, 2) and out.sum() == 4 and out[0, 1].sum() == 0
    ids = pad_stack([torch.tensor([3]), torch.tensor([4, 5])])
    assert ids.tolist() == [[3, -1], [4, 5]]
    mask = pad_stack([torch.tensor([True]), torch.tensor([True, True])])
    assert mask.tolist() == [[True, False], [True, True]]


def _rollout(chunk: int = 5, seed: int = 0):
    torch.manual_seed(seed)
    actor, critic = make_actor(), make_critic(None, BUSY)
    learner = Learner(
        actor, critic,
        torch.optim.Adam(actor.parameters(), lr=1e-3), torch.optim.Adam(critic.parameters()),
        ValueNormalizer(), torch.Generator().manual_seed(seed),
    )  # fmt: skip
    env = SwarmEnv(BUSY, num_envs=3)
    rollout, episode = collect(env, learner, chunk, seeds=[5, 6, 7])
    return learner, rollout, episode


def test_rollout_shapes_and_decision_mask() -> None:
    _, ro, episode = _rollout()
    t, e, n = BUSY.horizon, 3, BUSY.num_agents
    assert ro.actions.shape == ro.logp.shape == ro.rewards.shape == (t, e, n)
    assert ro.values.shape == (t + 1, e, n)
    assert ro.dones[-1].all() and not ro.dones[:-1].any()
    assert ro.resets[0].all() and not ro.resets[1:].any()
    k = ro.obs["task_mask"].shape[-1]
    assert ro.obs["action_mask"].shape == (t, e, n, k + 1)
    # decision = free with more than the idle action legal
    expected = ro.obs["free"] & ro.obs["action_mask"][..., 1:].any(-1)
    assert torch.equal(ro.decision, expected) and ro.decision.any()
    # a chunk start state every 5 steps; gate states padded with ids -1
    assert ro.states["gru"].shape[:3] == (5, e, n)
    assert (ro.states["gate_ids"][0] == -1).all()  # the initial state remembers nothing
    assert set(episode) >= {"tcr", "art", "acr", "return"}


def test_chunk_replay_reproduces_rollout_log_probs() -> None:
    # horizon 23 with chunks of 5: the last chunk is padded in time
    learner, ro, _ = _rollout(chunk=5)
    prepare(ro, learner.value_norm, PPOConfig())
    seen = 0
    for mb in ro.minibatches(3, torch.Generator().manual_seed(0)):
        # whole chunks, every agent
        state = mb.states
        for t in range(mb.actions.shape[0]):
            with torch.no_grad():
                logits, state, _ = learner.actor(
                    {k: v[t] for k, v in mb.obs.items()}, state, mb.resets[t]
                )
            logp, _ = log_prob_entropy(logits, mb.actions[t])
            m = mb.valid[t]
            torch.testing.assert_close(logp[m], mb.logp[t][m], atol=1e-5, rtol=0)
        # the per-agent rows used by the update, trimmed to the deciding agents
        rows = mb.actor_rows()
        state = rows.states
        for t in range(rows.actions.shape[0]):
            with torch.no_grad():
                logits, state, _ = learner.actor(
                    {k: v[t] for k, v in rows.obs.items()}, state, rows.resets[t]
                )
            logp, _ = log_prob_entropy(logits, rows.actions[t])
            d = rows.decision[t]
            torch.testing.assert_close(logp[d], rows.logp[t][d], atol=1e-5, rtol=0)
        seen += int(rows.decision.sum())
    assert seen == int(ro.decision.sum())  # every decision step is in exactly one minibatch


def test_update_changes_policy_and_keeps_kl_small() -> None:
    learner, ro, _ = _rollout()
    prepare(ro, learner.value_norm, PPOConfig())
    before = [p.detach().clone() for p in learner.actor.parameters()]
    stats = ppo_update(ro, *learner.parts(), PPOConfig(epochs=2, num_minibatches=2))
    assert {"loss_policy", "loss_value", "loss_entropy", "loss_grad_penalty", "approx_kl",
            "clip_fraction", "entropy"} <= set(stats)  # fmt: skip
    assert all(math.isfinite(v) for v in stats.values())
    assert stats["loss_grad_penalty"] > 0 and 0 <= stats["approx_kl"] < 0.05
    assert any(
        not torch.equal(a, b) for a, b in zip(before, learner.actor.parameters(), strict=True)
    )


def test_update_stops_on_nan_before_any_step() -> None:
    learner, ro, _ = _rollout()
    prepare(ro, learner.value_norm, PPOConfig())
    ro.returns = torch.full_like(ro.returns, math.nan)
    before = [p.detach().clone() for p in learner.critic.parameters()]
    with pytest.raises(NonFiniteError, match="loss/value is nan"):
        ppo_update(ro, *learner.parts(), PPOConfig())
    assert all(torch.equal(a, b) for a, b in zip(before, learner.critic.parameters(), strict=True))
    assert issubclass(NonFiniteError, ValueError)


def test_minibatch_count_is_checked() -> None:
    learner, ro, _ = _rollout(chunk=23)  # 1 chunk x 3 envs = 3 sequences
    prepare(ro, learner.value_norm, PPOConfig())
    with pytest.raises(ValueError, match="3 data chunks cannot fill 4 minibatches"):
        next(ro.minibatches(4, torch.Generator()))


# ----------------------------------------------------------------- the decision engine
def _decisions(seeds=(5, 6, 7)):
    learner, _, _ = _rollout()
    env = SwarmEnv(BUSY, num_envs=len(seeds))
    rollout, episode = collect_decisions(env, learner, list(seeds))
    return learner, rollout, episode


def test_decision_rollout_holds_exactly_the_decisions() -> None:
    learner, ro, _ = _rollout()
    env = SwarmEnv(BUSY, num_envs=3)
    dec, _ = collect_decisions(env, learner, [5, 6, 7])
    # the same episodes seen step by step: the same decision points
    assert dec.rewards.shape == (BUSY.horizon, 3, BUSY.num_agents)
    dense = dec.dense(torch.ones(dec.num_decisions, dtype=torch.bool))
    assert dense.sum() == dec.num_decisions > 0  # no (t, e, i) twice
    # the stored observations are decisions: free, with a task to choose
    assert bool(dec.obs["free"].all()) and bool((dec.obs["action_mask"].sum(-1) > 1).all())
    # each decision's graph holds the env's observation at that step, and says it decides
    assert bool(dec.graph_decides[dec.graph, dec.agent].all())
    assert int(dec.graph_decides.sum()) == dec.num_decisions
    got_time = dec.graph_obs["time"][dec.graph]
    torch.testing.assert_close(got_time, dec.step.float() * BUSY.dt)


def test_decision_replay_reproduces_rollout_log_probs_and_values() -> None:
    learner, dec, _ = _decisions()
    seen = torch.zeros(dec.num_decisions, dtype=torch.long)
    for obs, states, resets, idx in dec.actor_minibatches(3, torch.Generator().manual_seed(0)):
        with torch.no_grad():
            logits, _, _ = learner.actor(obs, states, resets)
        logp, _ = log_prob_entropy(logits, dec.actions[idx].unsqueeze(1))
        torch.testing.assert_close(logp[:, 0], dec.logp[idx], atol=1e-5, rtol=0)
        seen[idx] += 1
    assert bool((seen == 1).all())  # every decision in exactly one minibatch
    graphs = torch.zeros(dec.graph_decides.shape[0], dtype=torch.long)
    for chunks, idx in dec.critic_minibatches(2, torch.Generator().manual_seed(1), chunk=4):
        with torch.no_grad():
            values = learner.value_norm.denormalize(torch.cat([learner.critic(o) for o in chunks]))
        where = {int(g): row for row, g in enumerate(idx)}
        rows = torch.tensor([where.get(int(g), -1) for g in dec.graph])
        hit = rows >= 0
        torch.testing.assert_close(values[rows[hit], dec.agent[hit]], dec.values[hit],
                                   atol=1e-5, rtol=0)  # fmt: skip
        graphs[idx] += 1
    assert bool((graphs == 1).all())
    prepare_decisions(dec, learner.value_norm, PPOConfig())  # (after: it moves the normaliser)
    assert dec.advantages.shape == dec.returns.shape == (dec.num_decisions,)


def test_decision_update_changes_policy_and_keeps_kl_small() -> None:
    learner, dec, _ = _decisions()
    prepare_decisions(dec, learner.value_norm, PPOConfig())
    before = [p.detach().clone() for p in learner.actor.parameters()]
    stats = decision_update(dec, *learner.parts(), PPOConfig(epochs=2, num_minibatches=2))
    assert any(
        not torch.equal(a, b) for a, b in zip(before, learner.actor.parameters(), strict=True)
    )
    assert 0 <= stats["approx_kl"] < 0.05 and math.isfinite(stats["loss_value"])
    assert stats["loss_grad_penalty"] >= 0


def test_cached_propagation_gives_the_same_critic_values_bit_for_bit() -> None:
    # collect_decisions caches the nonzeros of every graph's eq. 24 matrix once; the
    # critic's minibatch values with the cache equal those that rebuild the matrix, in any
    # chunking, with either forward
    learner, dec, _ = _decisions()
    assert dec.propagation is not None
    g, n = dec.graph_decides.shape
    cached = dec.propagation
    chunks_of = [torch.arange(g), torch.randperm(g, generator=torch.Generator().manual_seed(2))]
    for sparse in (True, False):
        learner.critic.sparse = sparse
        dec.propagation = None
        with torch.no_grad():
            fresh = [learner.critic(dec.graph_obs_at(idx)) for idx in chunks_of]
            obs = dec.graph_obs_at(torch.arange(g))
            matrices = learner.critic.propagation(obs)
            dec.propagation = cached
            again = [learner.critic(dec.graph_obs_at(idx)) for idx in chunks_of]
        for a, b in zip(fresh, again, strict=True):
            assert torch.equal(a, b)
    # the cached entries are the matrices' between real nodes, renumbered per minibatch
    got = dec.graph_obs_at(torch.arange(g))
    w = matrices.shape[-1]
    rebuilt = dense_propagation(got["propagation_index"], got["propagation_values"], g, w)
    real = torch.cat([torch.ones(g, n, dtype=torch.bool), obs["global_task_mask"]], 1)
    both = real.unsqueeze(2) & real.unsqueeze(1)  # [G, W, W]
    assert torch.equal(rebuilt[both], matrices[both]) and bool(rebuilt[both].any())
    assert torch.equal(got["propagation_values"][1], rebuilt.transpose(1, 2)[
        tuple(got["propagation_index"])])  # fmt: skip
    b, row, col = got["propagation_index"]
    key = (b * w + row) * w + col
    assert bool((key[1:] > key[:-1]).all())  # graph, row, column order (the CSR layout)
    part = torch.tensor([g - 1, 0])
    some = dec.graph_obs_at(part)["propagation_index"]
    assert set(some[0].tolist()) == {0, 1}  # graph numbers of the minibatch
    # too large for the budget: not cached, and the values are rebuilt as before
    assert not dec.cache_propagation(learner.critic.propagation, max_bytes=1)
    assert dec.propagation is cached


def test_sparse_critic_equals_dense_on_recorded_graphs() -> None:
    # the message-passing forward and eq. 24's dense product: the same values and the same
    # gradients of the eq. 30 loss (the gradient penalty differentiated through as well)
    learner, dec, _ = _decisions()
    critic = learner.critic
    idx = dec.by_size(torch.arange(dec.graph_decides.shape[0]))
    decides = dec.graph_decides[idx]

    def loss_and_grads(sparse: bool, obs: dict) -> tuple[torch.Tensor, list[torch.Tensor]]:
        critic.sparse = sparse
        critic.zero_grad(set_to_none=True)
        values = critic(obs)
        penalty = gradient_penalty(masked_mean(values, decides), critic.parameters(), 1.0)
        (masked_mean(values**2, decides) + penalty).backward()
        return values.detach(), [p.grad.clone() for p in critic.parameters()]

    for cache in (dec.propagation, None):  # the cached entries, and matrices built anew
        dec.propagation = cache
        obs = dec.graph_obs_at(idx)
        dense_values, dense_grads = loss_and_grads(False, obs)
        sparse_values, sparse_grads = loss_and_grads(True, obs)
        torch.testing.assert_close(sparse_values, dense_values, atol=1e-5, rtol=0)
        for a, b in zip(sparse_grads, dense_grads, strict=True):
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)

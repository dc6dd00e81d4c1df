"""GAE (eq. 26-27) against a slow reference loop."""

import pytest
import torch

from stagrl.algorithms import gae
from stagrl.algorithms.gae import smdp_gae


def naive_gae(rewards, values, dones, gamma, lam):
    """Eq. 26 written out: A_t = sum_l (gamma lam)^l delta_{t+l}, stopping at episode ends."""
    t_len = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    for t in range(t_len):
        for idx in torch.cartesian_prod(*[torch.arange(s) for s in rewards.shape[1:]]):
            idx = tuple(idx.tolist()) if idx.dim() else (int(idx),)
            d_idx = idx[: dones.dim() - 1]
            total, weight = 0.0, 1.0
            for u in range(t, t_len):
                done = bool(dones[(u, *d_idx)])
                boot = 0.0 if done else gamma * float(values[(u + 1, *idx)])
                delta = float(rewards[(u, *idx)]) + boot - float(values[(u, *idx)])  # eq. 27
                total += weight * delta
                if done:
                    break
                weight *= gamma * lam
            adv[(t, *idx)] = total
    return adv, adv + values[:-1]


@pytest.mark.parametrize("agents_in_dones", [False, True])
def test_gae_matches_naive_loop_with_dones(agents_in_dones: bool) -> None:
    gen = torch.Generator().manual_seed(0)
    t_len, b, n = 9, 3, 2
    rewards = torch.randn(t_len, b, n, generator=gen)
    values = torch.randn(t_len + 1, b, n, generator=gen)
    shape = (t_len, b, n) if agents_in_dones else (t_len, b)
    dones = torch.rand(shape, generator=gen) < 0.25
    dones[3] = True  # at least one episode end everywhere
    adv, ret = gae(rewards, values, dones, gamma=0.9, lam=0.8)
    ref_adv, ref_ret = naive_gae(rewards, values, dones, 0.9, 0.8)
    torch.testing.assert_close(adv, ref_adv, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ret, ref_ret, rtol=1e-5, atol=1e-5)


def test_gae_special_cases() -> None:
    rewards = torch.tensor([[1.0], [2.0], [3.0]])  # [T=3, B=1]
    values = torch.tensor([[0.5], [0.25], [1.0], [4.0]])
    dones = torch.tensor([[False], [False], [False]])
    # lambda = 0: one-step TD errors
    adv, _ = gae(rewards, values, dones, gamma=0.5, lam=0.0)
    torch.testing.assert_close(adv, rewards + 0.5 * values[1:] - values[:-1])
    # gamma = lambda = 1: Monte Carlo return with the bootstrap, minus V(S_t)
    adv, ret = gae(rewards, values, dones, gamma=1.0, lam=1.0)
    torch.testing.assert_close(ret, torch.tensor([[10.0], [9.0], [7.0]]))
    # a done at the last step drops the bootstrap
    adv, ret = gae(rewards, values, torch.tensor([[False], [False], [True]]), 1.0, 1.0)
    torch.testing.assert_close(ret, torch.tensor([[6.0], [5.0], [3.0]]))


def test_gae_checks_shapes() -> None:
    with pytest.raises(ValueError, match=r"values must have shape \[T\+1"):
        gae(torch.zeros(4, 2), torch.zeros(4, 2), torch.zeros(4, 2), 0.99, 0.95)
    with pytest.raises(ValueError, match="dones must have T = 4 rows"):
        gae(torch.zeros(4, 2), torch.zeros(5, 2), torch.zeros(3, 2), 0.99, 0.95)


# ----------------------------------------------------------------- decision points (semi-MDP)
def test_smdp_gae_hand_made_episode() -> None:
    # one agent, 6 steps; decisions at t = 0 and t = 3; the episode ends with step 5
    g, lam = 0.9, 0.5
    r = torch.tensor([1.0, 0.0, 2.0, 0.0, 0.0, 4.0]).view(6, 1, 1)
    v = torch.tensor([10.0, 0.0, 0.0, 20.0, 0.0, 0.0]).view(6, 1, 1)  # read at decisions only
    d = torch.tensor([1, 0, 0, 1, 0, 0], dtype=torch.bool).view(6, 1, 1)
    done = torch.tensor([0, 0, 0, 0, 0, 1], dtype=torch.bool).view(6, 1)
    adv, ret = smdp_gae(r, v, d, done, g, lam)
    a1 = 0.0 + g * 0.0 + g**2 * 4.0 - 20.0  # R_1 = r3 + g r4 + g^2 r5, terminal after it
    r0 = 1.0 + g * 0.0 + g**2 * 2.0  # rewards between the decisions
    a0 = r0 + g**3 * 20.0 - 10.0 + g**3 * lam * a1
    torch.testing.assert_close(
        adv[:, 0, 0], torch.tensor([a0, 0, 0, a1, 0, 0], dtype=torch.float64)
    )
    torch.testing.assert_close(ret[0, 0, 0], torch.tensor(a0 + 10.0, dtype=torch.float64))
    # lambda per second: lam^3 between the two decisions
    adv_s, _ = smdp_gae(r, v, d, done, g, lam, lam_per_second=True)
    torch.testing.assert_close(
        adv_s[0, 0, 0], torch.tensor(a0 - g**3 * lam * a1 + g**3 * lam**3 * a1, dtype=torch.float64)
    )


def _random_rollout(seed: int, t: int = 40, b: int = 3, n: int = 4):
    gen = torch.Generator().manual_seed(seed)
    rewards = torch.randn(t, b, n, generator=gen, dtype=torch.float64)
    decision = torch.rand(t, b, n, generator=gen) < 0.3
    dones = torch.zeros(t, b, dtype=torch.bool)
    dones[t // 2, 0] = dones[-1] = True  # an episode end inside the rollout, and at its end
    return rewards, decision, dones, gen


def test_smdp_gae_with_lambda_one_is_per_step_gae_at_the_decisions() -> None:
    # lambda = 1: both are discounted return minus V, whatever the values in between
    rewards, decision, dones, gen = _random_rollout(0)
    values = torch.randn(
        rewards.shape[0] + 1, *rewards.shape[1:], generator=gen, dtype=torch.float64
    )
    values[-1] = 0.0  # after the last step: the episode has ended
    per_step, _ = gae(rewards, values, dones, 0.95, 1.0)
    smdp, _ = smdp_gae(rewards, values[:-1], decision, dones, 0.95, 1.0)
    torch.testing.assert_close(smdp[decision], per_step[decision])


def test_smdp_gae_per_second_lambda_is_per_step_gae_with_consistent_values() -> None:
    # with V_t = r_t + gamma V_{t+1} between decisions, per-step delta vanishes there and the
    # per-step GAE is the per-decision one with lambda^dt (the stated difference of ours:
    # lambda per decision instead of lambda^dt)
    g, lam = 0.9, 0.8
    rewards, decision, dones, gen = _random_rollout(1)
    t_len = rewards.shape[0]
    values = torch.zeros(t_len + 1, *rewards.shape[1:], dtype=torch.float64)
    for t in range(t_len - 1, -1, -1):
        nxt = torch.where(dones[t].unsqueeze(-1), 0.0, values[t + 1])
        consistent = rewards[t] + g * nxt
        values[t] = torch.where(
            decision[t],
            torch.randn(consistent.shape, generator=gen, dtype=torch.float64),
            consistent,
        )
    per_step, _ = gae(rewards, values, dones, g, lam)
    smdp, _ = smdp_gae(rewards, values[:-1], decision, dones, g, lam, lam_per_second=True)
    torch.testing.assert_close(smdp[decision], per_step[decision])
    per_decision, _ = smdp_gae(rewards, values[:-1], decision, dones, g, lam)
    assert not torch.allclose(per_decision[decision], per_step[decision])

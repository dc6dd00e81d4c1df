"""GAE (eq. 26-27) against a slow reference loop."""

import pytest
import torch

from stagrl.algorithms import gae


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

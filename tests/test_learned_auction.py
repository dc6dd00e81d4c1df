"""stagrl-auction: the edge scorer (shapes, masks, zero start), its imitation loss on
hand-checked cases, the untrained learner playing auction-cover's episodes, and a short
DAgger run whose checkpoint the policy loads."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stagrl.algorithms.scorer_bc import scorer_loss
from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.experiments.evaluate import run_episodes
from stagrl.experiments.train import train
from stagrl.experiments.train_scorer import teacher_labels
from stagrl.models.stgga_scorer import ScorerConfig, make_scorer
from stagrl.policies import make_policy
from stagrl.policies.auction import AuctionCoverPolicy
from stagrl.policies.auction_learned import LearnedAuctionPolicy

SMALL = ScenarioConfig(num_agents=8, horizon=60)


def _obs(seed: int = 3, steps: int = 25) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """An observation 25 steps in, and auction-cover's bids on it (``[E, N, K]``)."""
    env = SwarmEnv(SMALL, num_envs=2)
    obs = env.reset(seeds=[seed, seed + 1])
    policy = AuctionCoverPolicy(SMALL)
    policy.reset(2)
    for _ in range(steps):
        obs = env.step(*policy.act(obs))[0]
    assert bool(obs["task_mask"].any())
    return obs, policy.bids(obs, policy.clock.update(obs))


def test_scorer_shapes_masks_and_zero_start() -> None:
    torch.manual_seed(0)
    obs, base = _obs()
    scorer = make_scorer(None, SMALL)
    e, n, k = obs["task_mask"].shape
    ready = torch.zeros(e, n)
    f, state = scorer(obs, scorer.initial_state(e, n), base, ready)
    assert f.shape == (e, n, k) and state["gru"].shape == (e, n, 64)
    assert bool((f == 0).all())  # the head's last layer starts at 0: exactly nothing added
    with torch.no_grad():
        torch.nn.init.normal_(scorer.edge_head[-1].weight)
    f, _ = scorer(obs, scorer.initial_state(e, n), base, ready)
    live = torch.isfinite(base)
    assert bool((f[~live] == 0).all()) and bool((f[live] != 0).all())
    # agents in service are scored too (the actor's head scores free agents only)
    busy = obs["in_service"].unsqueeze(-1) & live
    assert bool(busy.any()) and bool((f[busy] != 0).all())
    # two more padding slots change no score
    pad = {key: v.clone() for key, v in obs.items()}
    for key in ("tasks", "edges", "claims", "task_mask", "task_id", "relayed"):
        if key in pad:
            v = pad[key]
            fill = -1 if key == "task_id" else 0
            extra = v.new_full((e, n, 2, *v.shape[3:]), fill)
            pad[key] = torch.cat([v, extra], 2)
    pad["action_mask"] = torch.cat([obs["action_mask"], obs["action_mask"][..., :2] & False], -1)
    base_pad = torch.cat([base, base.new_full((e, n, 2), -torch.inf)], -1)
    f_pad, _ = scorer(pad, scorer.initial_state(e, n), base_pad, ready)
    assert torch.allclose(f_pad[..., :k], f, atol=1e-5) and bool((f_pad[..., k:] == 0).all())
    with pytest.raises(ValueError, match="base must be"):
        scorer(obs, scorer.initial_state(e, n), base[..., :-1], ready)


def test_scorer_config_refuses_the_policy_head_rule() -> None:
    with pytest.raises(ValueError, match="prior must be off"):
        ScorerConfig(prior=1.0, intent=True)
    with pytest.raises(ValueError, match="temperature"):
        ScorerConfig(temperature=0.0)


def test_loss_on_a_hand_checked_case() -> None:
    inf = math.inf
    # one group, agents 0 and 1; task ids 5 and 7; agent 1 sees only task 7
    scores = torch.tensor([[[-10.0, -20.0], [-30.0, -inf]]])  # [1, 2, 2]
    ids = torch.tensor([[[5, 7], [7, -1]]])
    labels = torch.tensor([[7, 7]])  # a conflict in the labels is still a valid case
    t = 10.0
    out = scorer_loss(scores, ids, labels, t)
    # rows: agent 0 over (-1, -2) at -2; agent 1 has one slot (0 nats)
    row0 = -(-2.0 - math.log(math.exp(-1.0) + math.exp(-2.0)))
    assert float(out["loss_row"]) == pytest.approx((row0 + 0.0) / 2, rel=1e-5)
    # columns on task 7: bids -2 (agent 0) and -3 (agent 1)
    lse = math.log(math.exp(-2.0) + math.exp(-3.0))
    col = ((lse + 2.0) + (lse + 3.0)) / 2
    assert float(out["loss_col"]) == pytest.approx(col, rel=1e-5)
    assert float(out["agreement_row"]) == 0.5 and float(out["agreement_col"]) == 0.5
    # a label the agent cannot bid on counts nowhere
    none = scorer_loss(scores, ids, torch.tensor([[9, -1]]), t)
    assert float(none["loss_bc"]) == 0.0
    # gradients reach the scores, finite at the -inf padding
    s = scores.clone().requires_grad_(True)
    scorer_loss(s, ids, labels, t)["loss_bc"].backward()
    assert bool(torch.isfinite(s.grad).all()) and float(s.grad[0, 1, 1]) == 0.0


def test_untrained_scorer_plays_auction_cover() -> None:
    torch.manual_seed(1)
    base = run_episodes(AuctionCoverPolicy(SMALL), SMALL, 3, 40, num_envs=3, progress=False)
    learner = LearnedAuctionPolicy(SMALL, scorer=make_scorer(None, SMALL), compare=True)
    mine = run_episodes(learner, SMALL, 3, 40, num_envs=3, progress=False)
    for key, value in base.items():
        assert np.array_equal(value, mine[key], equal_nan=True), key
    assert learner.choices > 0 and learner.departures == 0


def test_teacher_labels_are_task_ids_the_matching_gives() -> None:
    obs, _ = _obs()
    teacher = make_policy("match-cover", SMALL)
    teacher.reset(2)
    labels = teacher_labels(teacher, obs)  # [E, N]
    free = (obs["target"] < 0) & ~obs["in_service"]
    gid = obs["global_task_id"]
    for e in range(2):
        ids = set(gid[e][gid[e] >= 0].tolist())
        got = labels[e][labels[e] >= 0].tolist()
        assert set(got) <= ids and len(got) == len(set(got))  # one agent per task
        assert bool((labels[e][~free[e] & ~obs["in_service"][e]] == -1).all())


def test_dagger_run_writes_a_checkpoint_the_policy_loads(tmp_path) -> None:
    from stagrl.algorithms import PPOConfig

    cfg = PPOConfig(num_envs=2, epochs=1, num_minibatches=2, bc_teacher="match-cover",
                    bc_iterations=2)  # fmt: skip
    out = train(
        "stagrl-auction", SMALL, cfg, ScorerConfig(hidden=16, gru_hidden=16), None,
        tmp_path / "run", iterations=2, progress=False, eval_every=0,
    )  # fmt: skip
    assert out["iteration"] == 2
    policy = make_policy("stagrl-auction", SMALL, checkpoint=out["checkpoint"])
    assert bool(policy.scorer.edge_head[-1].weight.abs().sum() > 0)  # the imitation moved it
    res = run_episodes(policy, SMALL, 2, 40, num_envs=2, progress=False)
    assert res["arrived"].shape == (2,) and float(res["arrived"].sum()) > 0
    with pytest.raises(ValueError, match="bc_iterations"):
        train(
            "stagrl-auction", SMALL, cfg, None, None, tmp_path / "run", iterations=3,
            resume=True, progress=False, eval_every=0,
        )  # fmt: skip

"""The packed edge scorer (models/stgga_scorer_packed.py) against the reference forward:
the same residuals (within 1e-4 s) and the same auction results on the observations of
whole episodes, for the shipped checkpoint and for a random scorer with the relay flag."""

from __future__ import annotations

import pytest
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.models.stgga_scorer import ScorerConfig, make_scorer
from stagrl.models.stgga_scorer_packed import PackedScorer
from stagrl.policies.auction_learned import DEFAULT_AUCTION_CHECKPOINT, LearnedAuctionPolicy
from stagrl.policies.learned import resolve_checkpoint

SMALL = ScenarioConfig(num_agents=10, horizon=80, arrival_rate=0.8)


def _lockstep(make, scenario: ScenarioConfig, seeds: list[int]) -> tuple[float, int, int]:
    """Play ``seeds`` with the reference policy ``make(packed=False)``, the packed one
    acting on the same observations. Returns the worst residual gap (s), the bids scored
    and the agents whose auction result differs."""
    ref, fast = make(packed=False), make(packed=True)
    env = SwarmEnv(scenario, num_envs=len(seeds))
    obs = env.reset(seeds=seeds)
    ref.reset(len(seeds), seeds)
    fast.reset(len(seeds), seeds)
    worst, scored, differ = 0.0, 0, 0
    for _ in range(scenario.horizon):
        out = ref.act(obs)
        fast.act(obs)
        live = torch.isfinite(ref.base_bids)
        assert torch.equal(live, torch.isfinite(fast.base_bids))
        if bool(live.any()):
            worst = max(worst, float((ref.residual - fast.residual)[live].abs().max()))
            assert bool((fast.residual[~live] == 0).all())
        scored += int(live.sum())
        differ += int((ref.held != fast.held).sum())
        obs, _reward, done, _info = env.step(*out)
        if bool(done.all()):
            break
    return worst, scored, differ


@pytest.mark.skipif(
    not resolve_checkpoint(None, DEFAULT_AUCTION_CHECKPOINT).is_file(),
    reason="the shipped stagrl-auction checkpoint is not in this tree",
)
def test_packed_scorer_keeps_the_shipped_checkpoints_decisions() -> None:
    scorer = LearnedAuctionPolicy(SMALL).scorer

    def make(packed: bool) -> LearnedAuctionPolicy:
        return LearnedAuctionPolicy(SMALL, scorer=scorer, packed=packed)

    worst, scored, differ = _lockstep(make, SMALL, [11, 12, 13])
    assert scored > 1000 and worst < 1e-4 and differ == 0


def test_packed_scorer_with_relay_and_a_random_head() -> None:
    scenario = ScenarioConfig(num_agents=10, horizon=60, arrival_rate=0.8, relay_hops=1)
    torch.manual_seed(0)
    scorer = make_scorer(ScorerConfig(relay=True, hidden=32, gru_hidden=32), scenario)
    with torch.no_grad():
        torch.nn.init.normal_(scorer.edge_head[-1].weight, std=0.5)
        scorer.edge_head[-1].bias.fill_(0.3)

    def make(packed: bool) -> LearnedAuctionPolicy:
        return LearnedAuctionPolicy(scenario, scorer=scorer, packed=packed)

    worst, scored, differ = _lockstep(make, scenario, [5, 6])
    assert scored > 500 and worst < 1e-4 and differ == 0


def test_packed_scorer_checks_its_inputs() -> None:
    with pytest.raises(ValueError, match="STGGAScorer"):
        PackedScorer(torch.nn.Linear(2, 2))
    scorer = PackedScorer(make_scorer(None, SMALL))
    env = SwarmEnv(SMALL, num_envs=1)
    obs = env.reset(seeds=[1])
    n, k = obs["task_mask"].shape[1:]
    with pytest.raises(ValueError, match="base must be"):
        scorer.step(obs, scorer.initial_state(1, n), torch.zeros(1, n, k + 1), torch.zeros(1, n))


def _gates_by_id(state: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """``((row, task id) [G, 2], gate [G, d'])`` of a stored state, sorted by row and id."""
    ids = state["gate_ids"]  # [R, K']
    row, col = (ids >= 0).nonzero(as_tuple=True)
    key = torch.stack([row, ids[row, col]], 1)
    order = torch.argsort(key[:, 0] * (1 << 30) + key[:, 1])
    return key[order], state["gate"][row, col][order]


def test_dagger_rows_stored_from_the_packed_state_replay_the_same() -> None:
    from stagrl.experiments.train_scorer import collect_labels
    from stagrl.policies import make_policy

    scenario = ScenarioConfig(num_agents=10, horizon=60, arrival_rate=1.0)
    torch.manual_seed(2)
    scorer = make_scorer(ScorerConfig(hidden=16, gru_hidden=16), scenario)
    with torch.no_grad():
        torch.nn.init.normal_(scorer.edge_head[-1].weight, std=0.5)
    data = {}
    for packed in (False, True):
        policy = LearnedAuctionPolicy(scenario, scorer=scorer, compare=True, packed=packed)
        env = SwarmEnv(policy.env_config(scenario), num_envs=2)
        teacher = make_policy("match-cover", scenario)
        data[packed], _episode, _diag = collect_labels(env, policy, teacher, [3, 4])
    ref, fast = data[False], data[True]
    assert ref.num_rows > 40 and ref.num_groups == fast.num_groups
    for key in ("group", "agent", "labels"):
        assert torch.equal(getattr(ref, key), getattr(fast, key)), key
    assert torch.allclose(ref.state["gru"], fast.state["gru"], atol=1e-5)
    # the same remembered gates (eq. 14's g_prev) per row and task id, whatever the width
    ref_gates, fast_gates = _gates_by_id(ref.state), _gates_by_id(fast.state)
    assert torch.equal(ref_gates[0], fast_gates[0]) and ref_gates[0].shape[0] > 100
    assert torch.allclose(ref_gates[1], fast_gates[1], atol=1e-5)
    rows = torch.arange(ref.num_rows)
    with torch.no_grad():
        s_ref, ids_ref, _ = ref.scores(scorer, rows)
        s_fast, ids_fast, _ = fast.scores(scorer, rows)
    live = torch.isfinite(s_ref)
    assert torch.equal(live, torch.isfinite(s_fast)) and torch.equal(ids_ref, ids_fast)
    assert torch.allclose(s_ref[live], s_fast[live], atol=1e-4)

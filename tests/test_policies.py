"""Allocators: the matching core vs brute force, deadline exclusion, rollout invariants."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import KEEP, RELEASE, SwarmEnv
from stagrl.policies import POLICIES, apply, make_policy
from stagrl.policies.hungarian import (
    CommittedHungarianPolicy,
    DeadlineHungarianPolicy,
    HungarianPolicy,
    assign,
    assign_batch,
    travel_time,
)

CFG = ScenarioConfig()  # L = 2000 m, v_max = 25 m/s, a_max = 5 m/s^2
TIME_SCALE = max(CFG.deadline_max, CFG.service_max)


# ----------------------------------------------------------------- assign vs brute force
def brute_force(cost: np.ndarray) -> tuple[int, float]:
    """Most allowed (finite) pairs, then least cost, over every partial injective map."""
    rows, cols = cost.shape
    best = (0, 0.0)
    for image in itertools.product(range(-1, cols), repeat=rows):
        used = [c for c in image if c >= 0]
        if len(used) != len(set(used)):
            continue
        pairs = [(r, c) for r, c in enumerate(image) if c >= 0]
        if any(not math.isfinite(cost[r, c]) for r, c in pairs):
            continue
        total = sum(cost[r, c] for r, c in pairs)
        if len(pairs) > best[0] or (len(pairs) == best[0] and total < best[1]):
            best = (len(pairs), total)
    return best


def check_matching(cost: np.ndarray, pick: np.ndarray) -> tuple[int, float]:
    assert pick.shape == (cost.shape[0],) and pick.dtype == np.int64
    used = pick[pick >= 0]
    assert len(used) == len(set(used.tolist())), "a column used twice"
    assert ((pick >= -1) & (pick < cost.shape[1])).all()
    pairs = [(r, int(c)) for r, c in enumerate(pick) if c >= 0]
    assert all(math.isfinite(cost[r, c]) for r, c in pairs), "a forbidden pair was used"
    return len(pairs), float(sum(cost[r, c] for r, c in pairs))


@pytest.mark.parametrize("forbid", [0.0, 0.4])
def test_assign_matches_brute_force(forbid):
    rng = np.random.default_rng(7)
    for _ in range(300):
        rows, cols = int(rng.integers(1, 5)), int(rng.integers(0, 6))
        cost = rng.uniform(-5.0, 100.0, (rows, cols)).round(1)
        cost[rng.random((rows, cols)) < forbid] = np.inf
        count, total = check_matching(cost, assign(cost))
        best_count, best_total = brute_force(cost)
        assert count == best_count, cost
        assert total == pytest.approx(best_total, abs=1e-9), cost


def test_assign_prefers_more_pairs_over_less_cost():
    # row 1 can only take column 0; the cheap matching {0: 0} leaves row 1 unmatched
    cost = np.array([[1.0, 1000.0], [50.0, np.inf]])
    assert assign(cost).tolist() == [1, 0]
    assert assign(np.full((2, 3), np.inf)).tolist() == [-1, -1]


def test_assign_batch_matches_per_matrix_assign():
    rng = np.random.default_rng(11)
    cost = rng.uniform(0.0, 3000.0, (6, 5, 7))
    cost[rng.random(cost.shape) < 0.5] = np.inf
    cost[2] = np.inf  # an env with nothing allowed
    batch = assign_batch(cost)
    for e in range(6):
        assert check_matching(cost[e], batch[e]) == check_matching(cost[e], assign(cost[e]))
    part = assign_batch(cost, np.array([1, 4]))
    assert (part[[0, 2, 3, 5]] == -1).all()
    assert (part[[1, 4]] == batch[[1, 4]]).all()


@pytest.mark.parametrize("bad", [np.zeros(3), np.array([[np.nan]]), np.array([[-np.inf]])])
def test_assign_rejects_bad_costs(bad):
    with pytest.raises(ValueError):
        assign(bad)


# ----------------------------------------------------------------- hand-made observations
def make_obs(agents, tasks, in_service=None, time=0.0, target=None) -> dict[str, torch.Tensor]:
    """One-env observation with agents at ``agents [(x, y)]`` (m) and tasks
    ``[(x, y, tau_rem, served)]``, agent i flying to column ``target[i]`` (-1: none); only
    the keys the global allocators read."""
    n, a = len(agents), len(tasks)
    agent = torch.zeros(1, n, 6)
    agent[0, :, :2] = torch.tensor(agents, dtype=torch.float32) / CFG.world_size
    agent[0, :, 5] = 1.0
    feats = torch.zeros(1, a, 6)
    for j, (x, y, rem, served) in enumerate(tasks):
        feats[0, j] = torch.tensor(
            [
                x / CFG.world_size,
                y / CFG.world_size,
                60 / TIME_SCALE,
                rem / TIME_SCALE,
                rem / 60,
                float(served),
            ]
        )
    busy = torch.zeros(1, n, dtype=torch.bool) if in_service is None else torch.tensor([in_service])
    return {
        "agent": agent,
        "global_tasks": feats,
        "global_task_mask": torch.ones(1, a, dtype=bool),
        "in_service": busy,
        "time": torch.tensor([time]),
        "global_target": torch.tensor([[-1] * n if target is None else target]),
    }


def test_travel_time_includes_ramp_allowance():
    assert travel_time(np.array(500.0), 25.0, 5.0) == pytest.approx(500 / 25 + 5)


def test_deadline_policy_skips_unreachable_nearest_task():
    # nearest task: 100 m -> 100/25 + 25/5 = 9 s needed, only 8.5 s left; other: 500 m, 60 s
    obs = make_obs([(1000, 1000)], [(1100, 1000, 8.5, 0), (1500, 1000, 60.0, 0)])
    assert HungarianPolicy(CFG).act(obs).tolist() == [[0]]
    assert DeadlineHungarianPolicy(CFG).act(obs).tolist() == [[1]]
    # with 9.5 s left the nearest one is reachable again
    obs = make_obs([(1000, 1000)], [(1100, 1000, 9.5, 0), (1500, 1000, 60.0, 0)])
    assert DeadlineHungarianPolicy(CFG).act(obs).tolist() == [[0]]


def test_deadline_policy_maximises_feasible_pairs_and_releases_the_rest():
    # min distance pairs 0-0 (50 m) and 1-1 (461 m), but agent 1 needs 461/25 + 5 = 23.4 s
    # for task 1 (22 s left); agent 0 can make task 1 (21 s) and agent 1 task 0 (17 s).
    # Agent 2 can make neither and is released.
    obs = make_obs(
        [(1000, 1000), (1050, 1300), (0, 0)], [(1050, 1000, 30.0, 0), (1400, 1000, 22.0, 0)]
    )
    assert HungarianPolicy(CFG).act(obs).tolist() == [[0, 1, RELEASE]]
    assert DeadlineHungarianPolicy(CFG).act(obs).tolist() == [[1, 0, RELEASE]]


def test_served_tasks_and_agents_in_service_are_left_alone():
    obs = make_obs(
        [(1000, 1000), (1200, 1200)],
        [(1000, 1000, 60.0, 1), (1500, 1000, 60, 0)],
        in_service=[True, False],
    )
    for policy in (HungarianPolicy(CFG), DeadlineHungarianPolicy(CFG)):
        assert policy.act(obs).tolist() == [[KEEP, 1]]


def test_committed_hungarian_keeps_travelling_agents_and_their_tasks():
    # agent 0 flies to task 0 although agent 1 is nearer to it: hungarian-dl swaps them
    # (1 -> 0, 0 -> 1); under eq. 3 agent 0 keeps task 0 and agent 1 gets task 1
    obs = make_obs(
        [(1000, 1000), (1450, 1000)],
        [(1500, 1000, 60.0, 0), (1000, 1100, 60.0, 0)],
        target=[0, -1],
    )
    assert DeadlineHungarianPolicy(CFG).act(obs).tolist() == [[1, 0]]
    assert CommittedHungarianPolicy(CFG).act(obs).tolist() == [[KEEP, 1]]
    # a free agent with no untargeted feasible task is released, not sent to a taken one
    obs = make_obs([(1000, 1000), (1450, 1000)], [(1500, 1000, 60.0, 0)], target=[0, -1])
    assert CommittedHungarianPolicy(CFG).act(obs).tolist() == [[KEEP, RELEASE]]


def test_committed_hungarian_never_retargets_in_a_rollout():
    retargeted = {}
    for name in ("hungarian-dl", "hungarian-dl-commit"):
        steps = list(rollout(name))
        retargeted[name] = sum(
            int(
                (
                    (obs["target"] >= 0) & (nxt["target"] >= 0) & (nxt["target"] != obs["target"])
                ).sum()
            )
            for obs, nxt, _ in steps
        )
        assert torch.equal(steps[-1][2]["episode"]["acr"], torch.zeros(4, dtype=torch.float64))
    assert retargeted["hungarian-dl"] > 0 and retargeted["hungarian-dl-commit"] == 0


def test_hungarian_recomputes_only_every_interval():
    obs = make_obs([(1000, 1000)], [(1100, 1000, 60.0, 0)], time=3.0)
    assert HungarianPolicy(CFG).act(obs).tolist() == [[KEEP]]
    assert HungarianPolicy(CFG, interval=3).act(obs).tolist() == [[0]]
    assert DeadlineHungarianPolicy(CFG).act(obs).tolist() == [[0]]


# ----------------------------------------------------------------- rollouts
SMALL = ScenarioConfig(num_agents=5, arrival_rate=0.3, horizon=60)


def rollout(name: str, num_envs: int = 4):
    """Yield ``(obs, next_obs, info)`` for every step of one batch of episodes."""
    env = SwarmEnv(SMALL, num_envs=num_envs, seed=3)
    policy = make_policy(name, SMALL)
    obs = env.reset()
    policy.reset(num_envs)
    done = torch.zeros(num_envs, dtype=torch.bool)
    while not bool(done.all()):
        next_obs, _, done, info = apply(env, policy, obs)
        yield obs, next_obs, info
        obs = next_obs


@pytest.mark.parametrize("name", ["hungarian", "hungarian-dl"])
def test_centralised_allocators_have_no_conflicts(name):
    steps = list(rollout(name))
    episode = steps[-1][2]["episode"]
    assert torch.equal(episode["acr"], torch.zeros(4, dtype=torch.float64))
    assert any(bool(next_obs["in_service"].any()) for _, next_obs, _ in steps)


def test_greedy_intent_defers_to_nearer_neighbours_and_conflicts_less():
    cfg = ScenarioConfig(num_agents=12, arrival_rate=0.4, horizon=150)
    acr = {}
    for name in ("greedy", "greedy-intent"):
        env, policy = SwarmEnv(cfg, num_envs=8, seed=3), make_policy(name, cfg)
        obs, done = env.reset(), torch.zeros(8, dtype=torch.bool)
        policy.reset(8)
        while not bool(done.all()):
            actions = policy.act(obs)
            if name == "greedy-intent" and obs["task_mask"].shape[-1] > 0:
                chosen = (actions - 1).clamp_min(0)
                pick = obs["claims"].gather(2, chosen[..., None, None].expand(-1, -1, 1, 3))
                picked = (actions > 0).unsqueeze(-1)
                assert not bool((picked & (pick[:, :, 0, 2:] > 0)).any())
                assert not bool((picked & (pick[:, :, 0, :1] * pick[:, :, 0, 1:2] > 0)).any())
            obs, _, done, info = env.step(actions)
        acr[name] = float(info["episode"]["acr"].mean())
    assert acr["greedy-intent"] < 0.5 * acr["greedy"]


def test_hungarian_changes_targets_only_on_recomputation_steps():
    retargeted = 0
    for obs, next_obs, _ in rollout("hungarian"):
        before, after = obs["target"], next_obs["target"]
        changed = after != before
        if round(float(obs["time"][0]) / SMALL.dt) % 10 == 0:
            retargeted += int((changed & (after >= 0)).sum())
        else:
            # between recomputations a target can only vanish (task served, done or expired)
            assert not bool((changed & (after >= 0)).any())
    assert retargeted > 0


# ----------------------------------------------------------------- registry and validation
def test_registry():
    assert POLICIES["hungarian"] is HungarianPolicy
    assert POLICIES["hungarian-dl"] is DeadlineHungarianPolicy
    assert POLICIES["hungarian-dl-commit"] is CommittedHungarianPolicy
    with pytest.raises(TypeError):  # it matches every step: no interval to set
        make_policy("hungarian-dl-commit", SMALL, interval=5)
    assert make_policy("hungarian", SMALL).interval == 10
    assert make_policy("hungarian-dl", SMALL).interval == 1
    assert make_policy("hungarian", SMALL, interval=5).interval == 5
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("nope", SMALL)


def test_policy_metadata_matches_the_paper_data():
    # the paper's labels live on the classes; a subclass must not inherit its parent's
    from stagrl.experiments.evaluate import paper_results

    labels = {cls.paper_label: name for name, cls in POLICIES.items() if cls.paper_label}
    assert labels == paper_results()["allocators"]
    assert all(cls.cost > 0 for cls in POLICIES.values())
    assert POLICIES["rolling-vrptw"].cost > POLICIES["stagrl"].cost > POLICIES["greedy"].cost
    for name, cls in POLICIES.items():
        if cls.learned:
            assert cls.default_checkpoint.startswith("checkpoints/"), name


def test_every_learned_policy_ships_its_checkpoint():
    # Tables 2 and 3 and the demo load these; the generalist's was trained on the ranges
    from stagrl.policies.learned import read_checkpoint, repo_root

    for name, cls in POLICIES.items():
        if cls.learned:
            assert (repo_root() / cls.default_checkpoint).is_file(), name

    def shipped(name: str) -> dict:
        return read_checkpoint(repo_root() / POLICIES[name].default_checkpoint)

    assert shipped("stagrl-generalist")["ranges"] == {"agents": [20, 60], "rate": [0.4, 1.0]}
    assert "ranges" not in shipped("stagrl-relay")


def test_live_actor_policy_is_built_by_its_constructor():
    from stagrl.policies.learned import ActorPolicy, MAPPOPolicy

    if not MAPPOPolicy.available():
        pytest.skip("no shipped MAPPO checkpoint")
    actor = make_policy("mappo", SMALL).actor
    live = MAPPOPolicy.from_actor(SMALL, actor, deterministic=False)
    assert isinstance(live, ActorPolicy) and live.name == "mappo" and live.checkpoint is None
    assert live.actor is actor and not live.deterministic
    with pytest.raises(ValueError, match="deterministic must be a bool"):
        ActorPolicy(SMALL, actor, deterministic=1)


@pytest.mark.parametrize("cls", [HungarianPolicy, DeadlineHungarianPolicy])
@pytest.mark.parametrize("interval", [0, -3, 2.0, True, None])
def test_invalid_interval(cls, interval):
    with pytest.raises(ValueError, match="interval"):
        cls(SMALL, interval=interval)


def test_flight_time_and_least_slack_rule_on_hand_made_slots():
    from stagrl.env.rules import flight_time, intent_lost, least_slack_slot

    # v = 10 m/s, a = 2 m/s^2: 50 m spent ramping; 100 m = 10 + 5 s, 8 m = 2 sqrt(4) s
    t = flight_time(torch.tensor([100.0, 50.0, 8.0, 0.0]), 10.0, 2.0)
    torch.testing.assert_close(t, torch.tensor([15.0, 10.0, 4.0, 0.0]))
    # slots: slack 5 (allowed), 2 (taken by a nearer neighbour), -1 (too late), 9
    slack = torch.tensor([[5.0, 2.0, -1.0, 9.0]])
    claims = torch.zeros(1, 4, 3)
    claims[0, 1] = torch.tensor([1.0, 1.0, 0.0])  # a nearer claimant: lost
    lost = intent_lost(claims)
    assert lost.tolist() == [[False, True, False, False]]
    assert least_slack_slot(~lost, slack).tolist() == [2 - 1]  # action 1 = slot 0
    claims[0, 0, 2] = 1.0  # a nearer free neighbour: slot 0 lost too -> slot 3
    assert least_slack_slot(~intent_lost(claims), slack).tolist() == [4]
    # a farther claimant (lead < 0): greedy-intent takes the task, the -yield rules leave it
    claims[0, 3] = torch.tensor([1.0, -0.5, 0.0])
    assert not bool(intent_lost(claims)[0, 3])
    assert intent_lost(claims, yield_claimed=True).tolist() == [[True, True, False, True]]
    assert least_slack_slot(~intent_lost(claims, True), slack).tolist() == [0]
    assert least_slack_slot(torch.tensor([[False, False, True, False]]), slack).tolist() == [0]
    assert least_slack_slot(torch.zeros(2, 0, dtype=torch.bool), torch.zeros(2, 0)).tolist() == [
        0,
        0,
    ]


def test_finish_rule_prefers_tasks_it_can_finish_before_the_horizon():
    from stagrl.env.rules import Kinematics, finishes_in_time, flight_time, least_slack_slot

    cfg = ScenarioConfig(num_agents=1)
    kin = Kinematics.of(cfg)
    scale = kin.time_scale
    # three slots 0 m away (no flight): service 40, 60, 80 s; 70 s left -> only the first two
    tasks = torch.zeros(1, 3, 5)
    tasks[0, :, 2] = torch.tensor([40.0, 60.0, 80.0]) / scale
    edges = torch.zeros(1, 3, 3)
    fin = finishes_in_time(tasks, edges, torch.tensor([70.0 / scale]), kin)
    assert fin.tolist() == [[True, True, False]]
    # the second slot 100 m away: its flight time added, it no longer finishes just before
    edges[0, 1, 2] = 100.0 / cfg.obs_radius
    eta = float(flight_time(torch.tensor(100.0), cfg.v_max, cfg.a_max))
    left = torch.tensor([(60.0 + eta - 0.01) / scale])
    assert finishes_in_time(tasks, edges, left, kin).tolist() == [[True, False, False]]
    # the preferred slots win when one is allowed and reachable; else plain least slack
    slack = torch.tensor([[9.0, 3.0, 1.0]])
    allowed = torch.ones(1, 3, dtype=torch.bool)
    assert least_slack_slot(allowed, slack).tolist() == [3]
    assert least_slack_slot(allowed, slack, fin).tolist() == [2]
    none = torch.zeros(1, 3, dtype=torch.bool)
    assert least_slack_slot(allowed, slack, none).tolist() == [3]
    late = torch.tensor([[False, True, True]])
    assert least_slack_slot(allowed, torch.tensor([[9.0, -1.0, 1.0]]), late).tolist() == [3]


def test_finish_rule_is_least_slack_yield_until_the_horizon_is_near():
    # least-slack-finish acts as least-slack-yield while every slot it may take can still
    # be finished; the two differ only where some cannot, near the horizon
    cfg = ScenarioConfig(num_agents=30, horizon=200)
    env = SwarmEnv(cfg, num_envs=3, seed=4)
    base, rule = make_policy("least-slack-yield", cfg), make_policy("least-slack-finish", cfg)
    obs = env.reset()
    differ_early = differ_late = 0
    for _ in range(cfg.horizon):
        act, ref = rule.act(obs), base.act(obs)
        diff = int((act != ref)[obs["free"]].sum())
        # 80 s of service + the longest flight within R_obs (21 s): every slot finishes
        early = float(obs["time_left"][0, 0]) * max(cfg.deadline_max, cfg.service_max) > 101.0
        differ_early += diff if early else 0
        differ_late += 0 if early else diff
        obs, _, done, _ = env.step(act)
        if bool(done.all()):
            break
    assert differ_early == 0 and differ_late > 0


def test_least_slack_policy_takes_the_urgent_reachable_task():
    cfg = ScenarioConfig(num_agents=2, arrival_rate=0.3)
    rule = make_policy("least-slack", cfg)
    scale = max(cfg.deadline_max, cfg.service_max)
    obs = {
        "task_mask": torch.tensor([[[True, True, True], [True, False, False]]]),
        "tasks": torch.zeros(1, 2, 3, 5),
        "edges": torch.zeros(1, 2, 3, 3),
        "claims": torch.zeros(1, 2, 3, 3),
    }
    # agent 0: near task with 60 s left, farther one with 30 s left, a third it cannot reach
    obs["tasks"][0, 0, :, 3] = torch.tensor([60.0, 30.0, 5.0]) / scale
    obs["edges"][0, 0, :, 2] = torch.tensor([50.0, 150.0, 390.0]) / cfg.obs_radius
    # agent 1: one task it cannot reach in time: idle
    obs["tasks"][0, 1, 0, 3] = 1.0 / scale
    obs["edges"][0, 1, 0, 2] = 300.0 / cfg.obs_radius
    assert rule.act(obs).tolist() == [[2, 0]]


def test_least_slack_yield_never_takes_a_claimed_task():
    # least-slack-yield acts as least-slack except where least-slack would take a task a
    # heard agent is flying to; at N = 30 it then leaves no two agents flying to one task
    # (every agent that observes a task hears every other that does: comm_radius = 2 R_obs)
    cfg = ScenarioConfig(num_agents=30)
    env = SwarmEnv(cfg, num_envs=4, seed=11)
    plain, yielding = make_policy("least-slack", cfg), make_policy("least-slack-yield", cfg)
    obs = env.reset()
    differ = 0
    for _ in range(150):
        act = yielding.act(obs)
        base = plain.act(obs)
        choice = obs["free"] & (act > 0)
        picked = obs["claims"][..., 0].gather(-1, (act - 1).clamp(min=0).unsqueeze(-1))
        assert not bool((picked.squeeze(-1) > 0)[choice].any())
        differ += int((act != base)[obs["free"]].sum())
        obs, _, _, info = env.step(act)
        travelling = (env.target >= 0) & ~env.in_service
        for e in range(4):
            ids = env.target[e][travelling[e]]
            assert ids.unique().numel() == ids.numel()
    assert differ > 0


def test_the_least_slack_family_and_the_actor_prior_share_one_rule():
    # one SlackRule (env/rules.py): each fixed member's, and the one an actor's prior_*
    # options give, which is the member the prior follows
    from stagrl.env.rules import SlackRule
    from stagrl.models.actor_config import ActorConfig

    rules = {name: POLICIES[name].rule for name in POLICIES if name.startswith("least-")}
    assert rules["least-slack"] == SlackRule()
    assert rules["least-cost-reach"] == SlackRule(True, True, 600.0, 2.0)
    prior = dict(prior=2.0, prior_yield=True, finish=True)
    assert ActorConfig(**prior).slack_rule() == rules["least-slack-finish"]
    relay = dict(prior, relay=True, prior_reach=600.0)
    assert ActorConfig(**relay).slack_rule() == rules["least-slack-reach"]
    cost = dict(relay, prior_flight_weight=2.0)
    assert ActorConfig(**cost).slack_rule() == rules["least-cost-reach"]
    # options replace the fields of an instance's rule, checked as before
    chosen = make_policy("least-cost-reach", ScenarioConfig(), reach=0.0, flight_weight=1.0)
    assert chosen.slack_rule == SlackRule(True, True, 0.0, 1.0)
    with pytest.raises(ValueError, match="least-cost-reach: reach must be metres"):
        make_policy("least-cost-reach", ScenarioConfig(), reach=-1.0)

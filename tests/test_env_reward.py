"""The step's stages as pure functions (env/tasks.py, env/reward.py) on hand-made cases,
the reward presets on event logs, and the deferral-proof metrics on a hand-made episode."""

import numpy as np
import pytest
import torch
from conftest import SMALL, greedy_actions

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.env import reward as rw
from stagrl.env import swarm_env
from stagrl.env import tasks as lifecycle
from stagrl.env.tasks import ACTIVE, COMPLETED, EXPIRED, IN_SERVICE, Episode

AGENTS = torch.arange(4).expand(1, 4)  # [1, 4]


def test_shared_targets_counts_only_travelling_agents() -> None:
    tgt = torch.tensor([[0, 0, 1, 2]])  # column 2 is the sink (width 3)
    travelling = torch.tensor([[True, True, True, False]])
    assert lifecycle.shared_targets(travelling, tgt, 3).tolist() == [[True, True, False, False]]
    travelling = torch.tensor([[True, False, True, False]])
    assert not lifecycle.shared_targets(travelling, tgt, 3).any()


def test_service_starts_lowest_index_wins() -> None:
    tgt = torch.tensor([[1, 0, 1, 0]])
    cand = torch.tensor([[False, True, True, True]])
    # task 0: agents 1 and 3 arrive, 1 wins; task 1: only agent 2 is a candidate
    assert lifecycle.service_starts(cand, tgt, 3, AGENTS).tolist() == [[False, True, True, False]]


def test_service_done_needs_tau_req_on_site_and_not_this_steps_start() -> None:
    in_service = torch.tensor([[True, True, True, False]])
    starts = torch.tensor([[False, False, True, False]])
    elapsed = torch.tensor([[40.0, 39.99995, 80.0, 90.0]])
    tau = torch.tensor([[40.0, 40.0, 40.0, 40.0]])
    done = lifecycle.service_done(in_service, starts, elapsed, tau)
    assert done.tolist() == [[True, True, False, False]]  # 1e-4 s tolerance


def test_expiring_only_arrived_unstarted_tasks_past_deadline() -> None:
    status = torch.tensor([[ACTIVE, ACTIVE, IN_SERVICE, ACTIVE, COMPLETED]], dtype=torch.int8)
    deadline = torch.tensor([[9.5, 11.0, 9.0, 9.0, 9.0]])
    arrival = torch.tensor([[0.0, 0.0, 0.0, 10.0, 0.0]])  # task 3 not yet arrived at t = 9
    assert lifecycle.expiring(status, deadline, arrival, 9.0, 10.0).tolist() == [
        [True, False, False, False, False]
    ]


def test_reward_terms_on_hand_made_cases() -> None:
    cfg = ScenarioConfig(w_comp=2.0, w_dist=0.5, w_exp=3.0)
    flown = torch.tensor([[10.0, 0.0, 4.0]])
    done = torch.tensor([[False, True, False]])
    margin = torch.tensor([[9.0, 0.25, 9.0]])
    assert rw.r_comp(done, margin).tolist() == [[0.0, 1.25, 0.0]]  # eq. 8
    assert rw.r_dist(flown).tolist() == [[-10.0, 0.0, -4.0]]  # eq. 9
    pos = torch.tensor([[[0.0, 0.0], [1000.0, 0.0], [300.0, 0.0]]])
    epos = torch.tensor([[[100.0, 0.0], [0.0, 0.0]]])
    # eq. 10: one expiring task near agents 0 and 2; the second slot is padding
    got = rw.r_exp(pos, epos, torch.tensor([[True, False]]), 400.0)
    assert got.tolist() == [[-1, 0, -1]]
    assert rw.r_exp_team(torch.tensor([3]), 3).tolist() == [[-1.0, -1.0, -1.0]]
    assert rw.r_start(done).tolist() == [[0.0, 1.0, 0.0]]
    assert torch.equal(rw.r_team(torch.tensor([[True, True, False]])), torch.full((1, 3), 2 / 3))
    total = rw.combine(rw.r_dist(flown), rw.r_comp(done, margin), got, cfg)  # eq. 7
    assert total.tolist() == [[-5.0 - 3.0, 2.5, -2.0 - 3.0]]


def _events_at(env: SwarmEnv, t: float, kind: str) -> list[dict]:
    return [v for v in env.events if v.get("t") == t and v["kind"] == kind]


@pytest.mark.parametrize("preset", ["tcr", "team", "team-done", "coop", "coop-done"])
def test_tcr_and_team_presets_pay_the_start_and_share_expiries(preset: str) -> None:
    """Under ``reward="tcr"`` only service starts (w_comp, to the starter) and expiries
    (w_exp / N each, to everyone) pay; completions pay nothing. ``team`` (and ``coop``,
    which differs only in the distance term) shares the start too (w_comp / N to
    everyone); ``team-done`` shares the completion instead and pays nothing for a start."""
    cfg = SMALL.replace(w_dist=0.0, reward=preset, w_comp=1.5, w_exp=0.6)
    env = SwarmEnv(cfg, num_envs=1, seed=2, record_events=True)
    obs = env.reset()
    seen = {"start": 0, "complete": 0, "expire": 0}
    for _ in range(cfg.horizon):
        obs, reward, _, _ = env.step(greedy_actions(obs))
        want = torch.zeros(cfg.num_agents)
        paid = "complete" if preset.endswith("-done") else "start"
        for v in _events_at(env, env.t, paid):
            if preset == "tcr":
                want[v["agent"]] += cfg.w_comp
            else:
                want += cfg.w_comp / cfg.num_agents
        expired = _events_at(env, env.t, "expire")
        want -= cfg.w_exp * len(expired) / cfg.num_agents
        for kind in seen:
            seen[kind] += len(_events_at(env, env.t, kind))
        assert torch.allclose(reward[0], want, atol=1e-6)
    assert min(seen.values()) > 0  # every kind of event happened in this episode


@pytest.mark.parametrize("team_preset", ["team", "team-done"])
def test_coop_shares_the_distance_term(team_preset: str) -> None:
    """``coop`` (``coop-done``) is ``team`` (``team-done``) with each agent's eq. 9 term
    replaced by the team's mean: every agent gets the same reward, the team's step sum is
    ``team``'s, and an agent's own flight costs it w_dist / N per metre."""
    cfg = SMALL.replace(w_dist=0.01, w_exp=0.6)
    coop = team_preset.replace("team", "coop")
    presets = {"team": team_preset, "coop": coop}
    envs = {k: SwarmEnv(cfg.replace(reward=p), num_envs=2, seed=4) for k, p in presets.items()}
    obs = {p: env.reset() for p, env in envs.items()}
    flew = False
    for _ in range(cfg.horizon):
        actions = greedy_actions(obs["team"])
        out = {p: env.step(actions) for p, env in envs.items()}
        obs = {p: o[0] for p, o in out.items()}
        team, coop = out["team"][1], out["coop"][1]
        assert torch.equal(coop, coop[:, :1].expand_as(coop))  # one reward for all
        torch.testing.assert_close(coop.sum(1), team.sum(1))
        # the agents' differences under team are their own flights, at w_dist per metre
        flown = (team - team[:, :1]) / -cfg.w_dist
        flew |= bool((flown.abs() > 1.0).any())
    assert flew


def test_presets_change_rewards_only() -> None:
    """The preset changes no dynamics: the same actions give the same episode."""
    out = {}
    for preset in ("paper", "tcr", "team", "team-done", "coop", "coop-done"):
        env = SwarmEnv(SMALL.replace(reward=preset), num_envs=2, seed=5)
        obs = env.reset()
        for _ in range(SMALL.horizon):
            obs, _, _, info = env.step(greedy_actions(obs))
        out[preset] = {k: v for k, v in info["episode"].items() if k != "return"}
    for key, value in out["paper"].items():
        for preset in ("tcr", "team", "team-done", "coop", "coop-done"):
            assert torch.equal(value.nan_to_num(-7), out[preset][key].nan_to_num(-7)), key


def test_unknown_reward_preset_is_an_error() -> None:
    with pytest.raises(ValueError, match="reward must be one of"):
        ScenarioConfig(reward="shaped")


def _two_task_episode(cfg: ScenarioConfig, seed: int) -> Episode:
    """One agent at the centre: task 0 at 100 m (deadline 30 s) is served; task 1 at 900 m
    (deadline 12 s) expires; task 2 arrives at t = 15 with a deadline past the horizon."""
    home = np.array([[500.0, 500.0]])
    pos = np.array([[600.0, 500.0], [500.0, 1400.0], [500.0, 600.0]])
    arrival = np.array([0.0, 0.0, 15.0])
    deadline = np.array([30.0, 12.0, 100.0])
    return Episode(seed, home, arrival, pos, deadline, np.full(3, 5.0))


def test_completion_and_on_time_rates_on_a_hand_made_episode(monkeypatch) -> None:
    monkeypatch.setattr(swarm_env, "sample_episode", _two_task_episode)
    cfg = ScenarioConfig(
        num_agents=1, horizon=40, world_size=2000.0, service_min=5.0, service_max=5.0
    )
    env = SwarmEnv(cfg, num_envs=1)
    obs = env.reset()
    for _ in range(cfg.horizon):
        ids = obs["task_id"][0, 0]
        a = int((ids == 0).nonzero()[0, 0]) + 1 if bool((ids == 0).any()) else 0
        obs, _, _, info = env.step(torch.tensor([[a if obs["free"][0, 0] else 0]]))
    ep = info["episode"]
    assert env.status[0, :3].tolist() == [COMPLETED, EXPIRED, ACTIVE]
    assert ep["arrived"].item() == 3 and ep["completed"].item() == 1
    assert ep["tcr"].item() == pytest.approx(50.0)  # 1 of the 2 resolved
    assert ep["completion_rate"].item() == pytest.approx(100 / 3)  # 1 of the 3 arrived
    assert ep["on_time_rate"].item() == pytest.approx(50.0)  # tasks 0 and 1 are due

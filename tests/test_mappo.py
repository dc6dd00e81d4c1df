"""MAPPO baseline: zero-padding and truncation (and its counter), the padded global state,
calibration recorded in the checkpoint, the registry and CLI, save/load, and the probe task
that STA-GRL's PPO learns (tests/test_train.py)."""

from pathlib import Path

import pytest
import torch
from conftest import random_actions
from test_train import PROBE, TINY, TINY_PPO, p_urgent, probe_episode

from stagrl import SwarmEnv
from stagrl.algorithms import ALGORITHMS, PPOConfig, calibrate_padding
from stagrl.cli import main
from stagrl.env import swarm_env
from stagrl.env.rules import Kinematics, finishes_in_time
from stagrl.experiments.train import train
from stagrl.models import MASKED_LOGIT, MLPActorConfig, MLPCriticConfig
from stagrl.models.mlp import (
    AGENT_BLOCK,
    GLOBAL_SLOT,
    SLOT_FEATURES,
    global_input,
    local_dim,
    local_input,
    make_mlp_actor,
    make_mlp_critic,
    slot_tasks,
)
from stagrl.policies import POLICIES
from stagrl.policies.learned import MADDPGPolicy, MAPPOPolicy, read_checkpoint


def busy_obs(num_envs: int = 2, steps: int = 30, rate: float = 3.0) -> dict[str, torch.Tensor]:
    """An observation with many tasks in view (idle agents, high arrival rate)."""
    cfg = TINY.replace(arrival_rate=rate, horizon=60, deadline_min=40.0, deadline_max=60.0)
    env = SwarmEnv(cfg, num_envs=num_envs)
    obs = env.reset(seed=3)
    for _ in range(steps):
        obs, _, _, _ = env.step(torch.zeros(num_envs, cfg.num_agents, dtype=torch.long))
    return obs


# ----------------------------------------------------------------- padding and truncation
def test_local_input_pads_truncates_and_counts() -> None:
    obs = busy_obs()
    counts = obs["task_mask"].sum(-1)  # [E, N]
    k = obs["task_mask"].shape[-1]
    assert k >= 4 and int(counts.max()) == k
    for k_pad in (k + 3, k, 2):
        x, amask, dropped = local_input(obs, k_pad)
        assert x.shape == (2, 3, 6 + k_pad * SLOT_FEATURES) and amask.shape == (2, 3, k_pad + 1)
        assert torch.equal(dropped, (counts - k_pad).clamp_min(0))  # the farthest are dropped
        kept = min(k, k_pad)
        # kept slots: the env's first (nearest) slots, unchanged; the rest zero
        assert torch.equal(slot_tasks(x, k_pad)[..., :kept, :], obs["tasks"][..., :kept, :] *
                           obs["task_mask"][..., :kept, None])  # fmt: skip
        assert not x[..., 6 + kept * SLOT_FEATURES :].any()
        assert torch.equal(amask[..., 1 : kept + 1], obs["action_mask"][..., 1 : kept + 1])
        assert not amask[..., kept + 1 :].any() and amask[..., 0].all()


def test_local_input_relay_flag_and_first_come_first_served() -> None:
    # MLPActorConfig.relay appends each slot's relayed flag; yield_claimed takes the slots
    # a heard agent flies to out of the action mask (both ours, as the STGGA actor's)
    cfg = TINY.replace(num_agents=6, horizon=60, relay_hops=1, comm_radius=900.0)
    env = SwarmEnv(cfg, num_envs=3)
    obs = env.reset(seed=5)
    gen = torch.Generator().manual_seed(0)
    seen_relay = seen_claim = 0
    for _ in range(cfg.horizon):
        k = obs["task_mask"].shape[-1]
        plain, amask, _ = local_input(obs, k)
        x, fcfs, _ = local_input(obs, k, relay=True, yield_claimed=True)
        width = SLOT_FEATURES + 1
        slots = x[..., 6:].reshape(3, 6, k, width)
        assert torch.equal(slots[..., :-1].reshape(3, 6, -1), plain[..., 6:])
        assert torch.equal(slots[..., -1], obs["relayed"].float() * obs["task_mask"])
        assert torch.equal(slot_tasks(x, k), slot_tasks(plain, k))
        claimed = obs["claims"][..., 0] > 0
        assert torch.equal(fcfs[..., 1:], amask[..., 1:] & ~claimed)
        assert torch.equal(fcfs[..., 0], amask[..., 0])
        seen_relay += int(obs["relayed"].sum())
        seen_claim += int((amask[..., 1:] & claimed).sum())
        obs, *_ = env.step(random_actions(obs, gen))
    assert seen_relay > 0 and seen_claim > 0
    actor = make_mlp_actor(MLPActorConfig(k_pad=4, relay=True, yield_claimed=True))
    assert actor.norm.normalized_shape == (6 + 4 * (SLOT_FEATURES + 1),)
    logits, _, _ = actor(obs, {})
    legal = local_input(obs, 4, relay=True, yield_claimed=True)[1]
    assert torch.equal(logits[..., :5] > MASKED_LOGIT, legal)


def test_local_input_finish_flag_reads_the_clock() -> None:
    # MLPActorConfig.finish appends, per slot, whether the task can be finished before the
    # horizon (ours, as ActorConfig.finish): 1 on the slots the finish rule prefers, 0 on
    # padding; it turns off as the horizon nears
    cfg = TINY.replace(horizon=120, arrival_rate=1.0)
    env = SwarmEnv(cfg, num_envs=2)
    obs = env.reset(seed=4)
    kin = Kinematics.of(cfg)
    on = off = 0
    for _ in range(cfg.horizon - 1):
        k = obs["task_mask"].shape[-1]
        plain, amask, _ = local_input(obs, k)
        x, fin_mask, _ = local_input(obs, k, finish=kin)
        slots = x[..., 6:].reshape(2, 3, k, SLOT_FEATURES + 1)
        assert torch.equal(slots[..., :-1].reshape(2, 3, -1), plain[..., 6:])
        expect = finishes_in_time(obs["tasks"], obs["edges"], obs["time_left"], kin)
        assert torch.equal(slots[..., -1], (expect & obs["task_mask"]).float())
        assert torch.equal(fin_mask, amask)  # the flag is an input, not a mask
        on += int((expect & obs["task_mask"]).sum())
        off += int((~expect & obs["task_mask"]).sum())
        obs, *_ = env.step(torch.zeros(2, 3, dtype=torch.long))
    assert on > 0 and off > 0
    actor = make_mlp_actor(MLPActorConfig(k_pad=4, finish=True), cfg)
    assert actor.norm.normalized_shape == (local_dim(4, finish=True),) == (6 + 4 * 13,)
    assert actor.kinematics == kin


def test_actor_maps_padded_slots_back_and_counts_drops() -> None:
    obs = busy_obs()
    k = obs["task_mask"].shape[-1]
    torch.manual_seed(0)
    actor = make_mlp_actor(MLPActorConfig(k_pad=2))
    logits, state, extras = actor(obs, actor.initial_state(2, 3))
    assert logits.shape == (2, 3, k + 1) and state == {}
    assert (logits[..., 3:] == MASKED_LOGIT).all()  # slots past K_pad can never be chosen
    assert (logits[..., :3] > MASKED_LOGIT).sum() > 0
    dropped = (obs["task_mask"].sum(-1) - 2).clamp_min(0)
    assert torch.equal(extras["dropped"], dropped)
    actor(obs, {})
    counters = actor.pop_counters()
    assert counters["pad/dropped_tasks"] == 2 * int(dropped.sum())
    assert counters["pad/observed_tasks"] == 2 * int(obs["task_mask"].sum())
    assert actor.pop_counters()["pad/dropped_tasks"] == 0  # cleared


def test_padding_changes_no_output() -> None:
    obs = busy_obs()
    torch.manual_seed(0)
    actor = make_mlp_actor(MLPActorConfig(k_pad=20))
    critic = make_mlp_critic(MLPCriticConfig(task_cap=40), TINY)
    logits, _, _ = actor(obs, {})
    values = critic(obs)
    # garbage in padded slots, and a wider observation with extra padding, change nothing
    noisy = dict(obs)
    for key in ("tasks", "edges", "claims"):
        noisy[key] = torch.where(
            obs["task_mask"].unsqueeze(-1), obs[key], torch.randn_like(obs[key])
        )
    g = obs["global_task_mask"].unsqueeze(-1)
    noisy["global_tasks"] = torch.where(
        g, obs["global_tasks"], torch.randn_like(obs["global_tasks"])
    )
    wide = {k: v for k, v in obs.items()}
    for key, fill in (("tasks", 5.0), ("edges", 5.0), ("claims", 5.0), ("task_mask", False),
                      ("task_id", -1), ("action_mask", False)):  # fmt: skip
        v = obs[key]
        wide[key] = torch.cat(
            [v, torch.full((*v.shape[:2], 4, *v.shape[3:]), fill, dtype=v.dtype)], 2
        )
    for other in (noisy, wide):
        other_logits, _, _ = actor(other, {})
        assert torch.allclose(other_logits[..., : logits.shape[-1]], logits)
        assert torch.allclose(critic(other), values)


def test_global_input_caps_tasks_and_keeps_targets() -> None:
    cfg = TINY.replace(arrival_rate=3.0, deadline_min=40.0, deadline_max=60.0, horizon=60)
    env = SwarmEnv(cfg, num_envs=2)
    obs = env.reset(seed=3)
    for t in range(25):
        act = torch.zeros(2, 3, dtype=torch.long)
        if t == 20:  # commit the agents that see a task to their farthest slot
            act = obs["task_mask"].sum(-1)
        obs, _, _, _ = env.step(act)
    open_ = obs["global_task_mask"].sum(-1)  # [E]
    cap = 2
    assert int(open_.min()) > cap
    state, dropped = global_input(obs, cap)
    assert state.shape == (2, 3 * AGENT_BLOCK + cap * GLOBAL_SLOT)
    assert torch.equal(dropped, open_ - cap)
    blocks = state[:, : 3 * AGENT_BLOCK].view(2, 3, AGENT_BLOCK)
    has = obs["global_target"] >= 0
    assert has.any()
    target_feat = obs["global_tasks"].gather(
        1, obs["global_target"].clamp_min(0).unsqueeze(-1).expand(-1, -1, 6)
    )
    # a target beyond the cap still shows in its agent's block
    assert torch.allclose(blocks[..., 8:][has], target_feat[has])
    assert torch.equal(blocks[..., 7], has.float())


# ----------------------------------------------------------------- calibration, registry
def test_calibration_is_recorded_in_the_checkpoint(tmp_path: Path) -> None:
    seeds = [0, 1]
    actor_cfg, critic_cfg = calibrate_padding(MLPActorConfig(), MLPCriticConfig(), TINY, seeds)
    env = SwarmEnv(TINY, num_envs=2)
    obs = env.reset(seeds=seeds)
    assert actor_cfg.k_pad >= int(obs["task_mask"].sum(-1).max()) and actor_cfg.k_pad >= 1
    fixed = calibrate_padding(MLPActorConfig(k_pad=7), MLPCriticConfig(task_cap=9), TINY, seeds)
    assert (fixed[0].k_pad, fixed[1].task_cap) == (7, 9)
    train("mappo", TINY, TINY_PPO, out_dir=tmp_path, iterations=1, progress=False,
          eval_every=1, eval_episodes=2)  # fmt: skip
    data = read_checkpoint(tmp_path / "checkpoint.pt", algo="mappo")
    assert data["actor_config"] == actor_cfg.to_dict()  # the same calibration rollout
    assert data["critic_config"] == critic_cfg.to_dict()
    assert data["ppo"] == TINY_PPO.to_dict()


def test_registry_and_policies() -> None:
    assert ALGORITHMS["mappo"].trainer == "ppo" and ALGORITHMS["maddpg"].trainer == "maddpg"
    assert POLICIES["mappo"] is MAPPOPolicy and POLICIES["maddpg"] is MADDPGPolicy
    assert MAPPOPolicy.default_checkpoint == "checkpoints/mappo-n30-l0.6.pt"
    assert MADDPGPolicy.default_checkpoint == "checkpoints/maddpg-n30-l0.6.pt"
    with pytest.raises(ValueError, match="k_pad is not set"):
        make_mlp_actor(MLPActorConfig())
    with pytest.raises(ValueError, match="k_pad must be None or a positive integer"):
        MLPActorConfig(k_pad=0)


def test_save_load_round_trip_and_cli(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    base = ["train", "mappo", "--agents", "3", "--set", "horizon=10", "--num-envs", "2",
            "--ppo", "epochs=1", "--eval-every", "1", "--eval-episodes", "2", "--no-progress",
            "--out", str(out)]  # fmt: skip
    assert main([*base, "--iterations", "1"]) == 0
    assert main(["train", "mappo", "--out", str(out), "--iterations", "2", "--resume",
                 "--no-progress"]) == 0  # fmt: skip
    capsys.readouterr()
    ckpt = out / "checkpoint.pt"
    config = TINY.replace(horizon=10)
    loaded = MAPPOPolicy(config, checkpoint=ckpt)
    data = read_checkpoint(ckpt, algo="mappo")
    assert data["iteration"] == 2
    live = MAPPOPolicy.from_actor(config, loaded.actor)
    env_a, env_b = SwarmEnv(config, num_envs=2), SwarmEnv(config, num_envs=2)
    oa, ob = env_a.reset(seed=5), env_b.reset(seed=5)
    for _ in range(config.horizon):
        a, b = loaded.act(oa), live.act(ob)
        assert torch.equal(a, b)
        oa, _, _, _ = env_a.step(a)
        ob, _, _, _ = env_b.step(b)
    assert main(["evaluate", "--policy", "mappo", "--checkpoint", str(ckpt), "--agents", "3",
                 "--set", "horizon=10", "--episodes", "2", "--no-progress"]) == 0  # fmt: skip
    assert "mappo" in capsys.readouterr().out
    for argv, match in (
        (["evaluate", "--policy", "maddpg", "--checkpoint", str(ckpt), "--agents", "3"],
         "for algorithm 'mappo', not 'maddpg'"),
        ([*base, "--iterations", "3", "--maddpg", "tau=0.1", "--resume"],
         "--maddpg does not apply"),
    ):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("stagrl: error:") and match in err and err.count("\n") == 1


# ----------------------------------------------------------------- the probe task
def test_mappo_learns_the_probe_task(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(swarm_env, "sample_episode", probe_episode)
    torch.manual_seed(0)
    assert p_urgent(make_mlp_actor(MLPActorConfig(k_pad=2))) < 0.6  # untrained: about 1/3
    train("mappo", scenario=PROBE, ppo_config=PPOConfig(num_envs=32, epochs=4), out_dir=tmp_path,
          iterations=30, eval_every=0, progress=False)  # fmt: skip
    policy = MAPPOPolicy(PROBE, checkpoint=tmp_path / "checkpoint.pt")
    assert policy.actor.k_pad == 2
    assert p_urgent(policy.actor) > 0.9

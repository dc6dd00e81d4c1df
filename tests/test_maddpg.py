"""MADDPG baseline: Gumbel-softmax -> task index, action embedding, target-network (Polyak)
update, replay-buffer wrap-around, checkpoints / resume / NaN guard with the STA-GRL run
machinery, the CLI, and the probe task of tests/test_train.py."""

import copy
import csv
import math
from pathlib import Path

import pytest
import torch
from test_train import PROBE, TINY, probe_episode

from stagrl import SwarmEnv
from stagrl.algorithms import NonFiniteError
from stagrl.algorithms.maddpg import (
    MADDPGConfig,
    ReplayBuffer,
    action_embedding,
    epsilon,
    explore,
    gumbel_softmax,
    pick_deciders,
    soft_update,
    to_index,
)
from stagrl.cli import main
from stagrl.config import ScenarioConfig
from stagrl.env import swarm_env
from stagrl.experiments import train_maddpg as tm
from stagrl.experiments.evaluate import EVAL_SEED, run_episodes
from stagrl.experiments.train import COLUMNS
from stagrl.models import MASKED_LOGIT, MLPActorConfig, MLPCriticConfig, make_q_critic
from stagrl.models.mlp import make_mlp_actor
from stagrl.policies.learned import MADDPGPolicy, read_checkpoint

TINY_MADDPG = MADDPGConfig(
    num_envs=2, batch_size=16, buffer_size=200, updates_per_iteration=3, learning_starts=16
)


def fit(out: Path, iterations: int, resume: bool = False, **kw):
    return tm.train_maddpg(
        scenario=TINY, maddpg_config=TINY_MADDPG, out_dir=out, iterations=iterations,
        resume=resume, progress=False, eval_every=2, eval_episodes=2, **kw,
    )  # fmt: skip


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


# ----------------------------------------------------------------- continuous -> discrete
def test_gumbel_softmax_maps_to_legal_indices_with_softmax_frequencies() -> None:
    gen = torch.Generator().manual_seed(0)
    logits = torch.tensor([0.0, 1.0, MASKED_LOGIT, 2.0]).expand(20_000, 4)
    soft = gumbel_softmax(logits, 1.0, gen)
    assert torch.allclose(soft.sum(-1), torch.ones(20_000)) and (soft[:, 2] == 0).all()
    picks = to_index(soft)  # argmax of a Gumbel-softmax sample = a sample of softmax(logits)
    freq = torch.bincount(picks, minlength=4).float() / 20_000
    assert freq[2] == 0
    assert torch.allclose(freq, torch.softmax(logits[0], -1), atol=0.015)
    # low temperature: (nearly) one-hot; evaluation: the argmax of the output itself
    cold = gumbel_softmax(logits[:100], 1e-3, gen)
    assert torch.allclose(cold.max(-1).values, torch.ones(100))
    assert (to_index(logits) == 3).all()


def test_exploration_schedule_and_actions() -> None:
    cfg = MADDPGConfig(eps_start=1.0, eps_end=0.1, eps_decay_steps=100)
    assert epsilon(0, cfg) == 1.0 and math.isclose(epsilon(50, cfg), 0.55)
    assert epsilon(100, cfg) == epsilon(10**6, cfg) == pytest.approx(0.1)
    gen = torch.Generator().manual_seed(1)
    logits = torch.tensor([5.0, MASKED_LOGIT, 0.0, MASKED_LOGIT]).expand(4000, 4)
    amask = logits > MASKED_LOGIT
    uniform = explore(logits, amask, 1.0, gen)
    assert (
        set(uniform.tolist()) == {0, 2} and abs(float((uniform == 2).float().mean()) - 0.5) < 0.05
    )
    greedyish = explore(logits, amask, 0.0, gen)
    assert float((greedyish == 0).float().mean()) > 0.98  # Gumbel-max of a peaked output


def test_action_embedding_and_deciders() -> None:
    tasks = torch.arange(2 * 3 * 2 * 5, dtype=torch.float32).view(2, 3, 2, 5)  # [B, N, K, 5]
    onehot = torch.nn.functional.one_hot(torch.tensor([[2, 0, 1], [1, 1, 2]]), 3).float()
    free = torch.tensor([[True, True, False], [True, True, True]])
    emb = action_embedding(onehot, tasks, free)
    assert emb.shape == (2, 3, 7)
    assert torch.equal(emb[0, 0], torch.cat([torch.tensor([1.0, 0.0]), tasks[0, 0, 1]]))
    assert torch.equal(emb[0, 1], torch.tensor([1.0, 1.0, 0, 0, 0, 0, 0]))  # idle
    assert not emb[0, 2].any()  # committed: its action is ignored by the env
    decision = torch.tensor([[False, True, True], [False, False, False]])
    picked = pick_deciders(decision, torch.Generator().manual_seed(0))
    assert picked[0].sum() == 1 and (picked[0] <= decision[0]).all() and not picked[1].any()


def test_soft_update_is_polyak_averaging() -> None:
    torch.manual_seed(0)
    critic = make_q_critic(MLPCriticConfig(task_cap=4), TINY)
    target = copy.deepcopy(critic)
    for p in critic.parameters():
        p.data.add_(1.0)
    before = [p.clone() for p in target.parameters()]
    soft_update(target, critic, 0.25)
    for t, s, b in zip(target.parameters(), critic.parameters(), before, strict=True):
        assert torch.allclose(t, 0.25 * s + 0.75 * b)
    soft_update(target, critic, 0.0)
    soft_update(target, critic, 1.0)
    pairs = zip(target.parameters(), critic.parameters(), strict=True)
    assert all(torch.equal(t, s) for t, s in pairs)


# ----------------------------------------------------------------- replay buffer
def test_replay_buffer_wraps_around() -> None:
    buf = ReplayBuffer(capacity=5, num_agents=2, local_dim=3, k_pad=1, state_dim=4)

    def batch(start: int, e: int = 2) -> dict[str, torch.Tensor]:
        ids = torch.arange(start, start + e, dtype=torch.float32)
        out = {
            "local": ids.view(e, 1, 1).expand(e, 2, 3), "amask": torch.ones(e, 2, 2, dtype=bool),
            "free": torch.ones(e, 2, dtype=bool), "state": ids.view(e, 1).expand(e, 4),
            "action": torch.ones(e, 2, dtype=torch.long), "reward": ids.view(e, 1).expand(e, 2),
            "done": torch.zeros(e, dtype=bool),
        }  # fmt: skip
        out.update({f"next_{k}": out[k] for k in ReplayBuffer.NEXT})
        return out

    for start in (0, 2):
        buf.add(batch(start))
    assert (len(buf), buf.pos) == (4, 4)
    buf.add(batch(4))  # rows 4 and 0: the oldest (id 0) is overwritten
    assert (len(buf), buf.pos) == (5, 1)
    assert buf.data["reward"][:, 0].tolist() == [5.0, 1.0, 2.0, 3.0, 4.0]
    sample = buf.sample(200, torch.Generator().manual_seed(0))
    assert set(sample["reward"][:, 0].tolist()) == {1.0, 2.0, 3.0, 4.0, 5.0}
    copy_ = ReplayBuffer(capacity=5, num_agents=2, local_dim=3, k_pad=1, state_dim=4)
    copy_.load_state_dict(buf.state_dict())
    assert (copy_.pos, len(copy_)) == (1, 5)
    assert all(torch.equal(v, buf.data[k]) for k, v in copy_.data.items())
    with pytest.raises(ValueError, match="replay field state: expected shape"):
        bad = batch(0)
        bad["state"] = torch.zeros(2, 3)
        buf.add(bad)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0, 2, 3, 1, 4)


def test_replay_buffer_rollback_undoes_adds_since_mark() -> None:
    buf = ReplayBuffer(capacity=5, num_agents=1, local_dim=1, k_pad=1, state_dim=1)

    def batch(start: int, e: int = 2) -> dict[str, torch.Tensor]:
        ids = torch.arange(start, start + e, dtype=torch.float32)
        out = {
            "local": ids.view(e, 1, 1), "amask": torch.ones(e, 1, 2, dtype=bool),
            "free": torch.ones(e, 1, dtype=bool), "state": ids.view(e, 1),
            "action": torch.ones(e, 1, dtype=torch.long), "reward": ids.view(e, 1),
            "done": torch.zeros(e, dtype=bool),
        }  # fmt: skip
        out.update({f"next_{k}": out[k] for k in ReplayBuffer.NEXT})
        return out

    buf.add(batch(0))
    buf.add(batch(2))
    buf.rollback()  # no mark: nothing to undo
    assert (len(buf), buf.pos) == (4, 4)
    before = {k: v.clone() for k, v in buf.data.items()}
    buf.mark()
    buf.add(batch(4))  # wraps: overwrites row 0
    buf.add(batch(6))  # overwrites rows 1 and 2
    buf.rollback()
    assert (len(buf), buf.pos) == (4, 4)
    assert all(torch.equal(before[k][:4], v[:4]) for k, v in buf.data.items())


def test_interrupt_mid_iteration_resumes_to_a_straight_run(tmp_path: Path, monkeypatch) -> None:
    real_step, calls = tm.maddpg_step, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2 * TINY_MADDPG.updates_per_iteration + 1:  # in iteration 3
            raise KeyboardInterrupt("SIGTERM")
        return real_step(*args, **kwargs)

    monkeypatch.setattr(tm, "maddpg_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        fit(tmp_path / "a", 5, checkpoint_every_s=1e9)
    monkeypatch.setattr(tm, "maddpg_step", real_step)
    saved = read_checkpoint(tmp_path / "a" / "checkpoint.pt", algo="maddpg")
    assert saved["iteration"] == 2
    replay = torch.load(tmp_path / "a" / "replay.pt", weights_only=True)
    assert replay["iteration"] == 2 and replay["buffer"]["size"] == 2 * 2 * TINY.horizon
    fit(tmp_path / "a", 3, resume=True)
    fit(tmp_path / "b", 3)
    a = read_checkpoint(tmp_path / "a" / "checkpoint.pt", algo="maddpg")
    b = read_checkpoint(tmp_path / "b" / "checkpoint.pt", algo="maddpg")
    for key in ("actor", "critic", "target_actor", "target_critic"):
        for name, tensor in a[key].items():
            assert torch.equal(tensor, b[key][name]), f"{key}.{name}"


def test_resume_without_its_replay_is_an_error_unless_allowed(tmp_path: Path) -> None:
    fit(tmp_path, 1)
    torch.save({"iteration": 0, "buffer": {}}, tmp_path / "replay.pt")
    with pytest.raises(ValueError, match="from iteration 0, the checkpoint from 1.*--allow-emp"):
        fit(tmp_path, 2, resume=True)
    (tmp_path / "replay.pt").unlink()
    with pytest.raises(ValueError, match="replay.pt is missing; --allow-empty-replay"):
        fit(tmp_path, 2, resume=True)
    assert fit(tmp_path, 2, resume=True, allow_empty_replay=True)["iteration"] == 2


# ----------------------------------------------------------------- training machinery
def test_run_writes_checkpoint_csv_and_resumes_exactly(tmp_path: Path) -> None:
    result = fit(tmp_path / "a", 2)
    assert result["env_steps"] == 2 * 2 * TINY.horizon
    fit(tmp_path / "a", 3, resume=True)
    fit(tmp_path / "b", 3)
    a = read_checkpoint(tmp_path / "a" / "checkpoint.pt", algo="maddpg")
    b = read_checkpoint(tmp_path / "b" / "checkpoint.pt", algo="maddpg")
    assert a["maddpg"] == TINY_MADDPG.to_dict() and a["actor_config"]["k_pad"] >= 1
    assert a["critic_config"]["task_cap"] >= 1 and a["iteration"] == 3
    for key in ("actor", "critic", "target_actor", "target_critic"):
        for name, tensor in a[key].items():
            assert torch.equal(tensor, b[key][name]), f"{key}.{name}"
    ra, rb = rows(tmp_path / "a" / "progress.csv"), rows(tmp_path / "b" / "progress.csv")
    assert list(ra[0]) == list(COLUMNS)  # the same CSV format as PPO
    assert [r["iteration"] for r in ra] == ["1", "2", "3"]
    for key in ("loss/policy", "loss/value", "tcr", "eval/tcr"):
        assert [r[key] for r in ra] == [r[key] for r in rb], key
    assert ra[0]["approx_kl"] == "" and ra[0]["loss/value"] != "" and ra[1]["eval/tcr"] != ""
    assert (tmp_path / "a" / "replay.pt").is_file()
    with pytest.raises(ValueError, match="already holds a run"):
        fit(tmp_path / "a", 4)
    with pytest.raises(ValueError, match="another MADDPG config: tau=0.5"):
        tm.train_maddpg(scenario=TINY, maddpg_config=TINY_MADDPG.replace(tau=0.5),
                        out_dir=tmp_path / "a", iterations=4, resume=True)  # fmt: skip


def test_nan_guard_keeps_last_good_checkpoint(tmp_path: Path, monkeypatch) -> None:
    fit(tmp_path, 1)
    real_step = tm.maddpg_step

    def poisoned(batch, nets, *args, **kwargs):
        stats = real_step(batch, nets, *args, **kwargs)
        with torch.no_grad():
            nets["actor"].out.weight[0, 0] = math.nan
        return stats

    monkeypatch.setattr(tm, "maddpg_step", poisoned)
    # the poisoned actor makes the next step's actor loss NaN: stopped before that step
    with pytest.raises(NonFiniteError, match=r"loss/policy is nan in an actor step") as err:
        fit(tmp_path, 3, resume=True)
    assert "\n" not in str(err.value)
    data = read_checkpoint(tmp_path / "checkpoint.pt", algo="maddpg")
    assert data["iteration"] == 1
    MADDPGPolicy(TINY, checkpoint=tmp_path / "checkpoint.pt")  # still loadable


def test_cli_train_resume_and_errors(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    base = ["train", "maddpg", "--agents", "3", "--set", "horizon=10", "--num-envs", "2",
            "--maddpg", "batch_size=8", "--maddpg", "learning_starts=8", "--maddpg",
            "buffer_size=100", "--maddpg", "updates_per_iteration=2", "--eval-every", "1",
            "--eval-episodes", "2", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main([*base, "--iterations", "1"]) == 0
    assert main(["train", "maddpg", "--out", str(out), "--iterations", "2", "--resume",
                 "--no-progress"]) == 0  # fmt: skip
    assert read_checkpoint(out / "checkpoint.pt", algo="maddpg")["iteration"] == 2
    # the same command again with --resume: its actor options leave k_pad unset (None),
    # which the new run calibrated; the checkpoint's width holds, a set one must match
    assert main([*base, "--actor", "relay=false", "--iterations", "3", "--resume"]) == 0
    assert read_checkpoint(out / "checkpoint.pt", algo="maddpg")["iteration"] == 3
    capsys.readouterr()
    assert main([*base, "--actor", "k_pad=99", "--iterations", "4", "--resume"]) == 2
    assert "k_pad=99" in capsys.readouterr().err
    for argv, match in (
        ([*base, "--iterations", "3", "--ppo", "lr=1e-3"], "--ppo does not apply to maddpg"),
        ([*base, "--iterations", "3", "--maddpg", "tau=2"], "tau must be in [0, 1]"),
        ([*base, "--iterations", "3", "--maddpg", "nope=1"], "unknown field(s) ['nope']"),
        ([*base, "--iterations", "4"], "already holds a run"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("stagrl: error:") and match in err and err.count("\n") == 1
    assert main(["evaluate", "--policy", "maddpg", "--checkpoint", str(out / "checkpoint.pt"),
                 "--agents", "3", "--set", "horizon=10", "--episodes", "2",
                 "--no-progress"]) == 0  # fmt: skip


# ----------------------------------------------------------------- the probe task
def test_maddpg_learns_the_probe_task(tmp_path: Path, monkeypatch) -> None:
    """Argmax actions on held-out probe episodes: serve the urgent task first (both tasks
    completed). Idle at t = 0 and the urgent task next is almost as good, so the test reads
    the choice among the tasks and the completion rate, not P(urgent) itself.

    MADDPG finds this policy and can lose it again later in the run (with the seed and the
    floating-point rounding of the CPU's kernels, a run ended at 50-74 % TCR on 64
    held-out episodes after peaking), so the checkpoint is the one selected on validation
    episodes (``keep_best``), as for any unstable learner; test episodes stay held out."""
    monkeypatch.setattr(swarm_env, "sample_episode", probe_episode)
    torch.manual_seed(0)
    cfg = MADDPGConfig(num_envs=32, batch_size=256, buffer_size=20_000, learning_starts=256,
                       updates_per_iteration=40, eps_decay_steps=8_000, tau=0.05)  # fmt: skip
    tm.train_maddpg(scenario=PROBE, maddpg_config=cfg, out_dir=tmp_path, iterations=30,
                    eval_every=3, eval_episodes=32, eval_seed=2_000_000, keep_best=True,
                    progress=False)  # fmt: skip
    policy = MADDPGPolicy(PROBE, checkpoint=tmp_path / "best.pt")
    env = SwarmEnv(PROBE, num_envs=64)
    obs = env.reset(seed=EVAL_SEED)
    with torch.no_grad():
        logits, _, _ = policy.actor(obs, {})
    urgent = obs["task_id"][:, 0] == 0  # [E, K]
    task_logits = logits[:, 0, 1:]
    assert float((task_logits.argmax(-1) == urgent.long().argmax(-1)).float().mean()) > 0.9
    tcr = run_episodes(policy, PROBE, 64, EVAL_SEED, num_envs=64, progress=False)["tcr"]
    assert float(tcr.mean()) > 90.0
    untrained = MADDPGPolicy.from_actor(PROBE, make_mlp_actor(MLPActorConfig(k_pad=2)))
    assert (
        run_episodes(untrained, PROBE, 64, EVAL_SEED, num_envs=64, progress=False)["tcr"].mean()
        < 80.0
    )


# ----------------------------------------------------------------- the imitation start
def test_imitation_phase_reproduces_its_teacher_on_held_out_observations(tmp_path: Path) -> None:
    """Behaviour cloning of the MADDPG actor from least-slack (DAgger mixing): on held-out
    episodes its argmax equals the teacher's action at >= 85 % of the decisions (the bar of
    the PPO imitation test), and the log has the imitation columns."""
    from stagrl.algorithms.maddpg import decision_mask
    from stagrl.policies import make_policy

    cfg = ScenarioConfig(num_agents=6, arrival_rate=0.3, horizon=120)
    maddpg = MADDPGConfig(num_envs=16, batch_size=128, buffer_size=4_000, learning_starts=128,
                          updates_per_iteration=2, bc_teacher="least-slack", bc_iterations=12,
                          bc_epochs=8, bc_lr=3e-3)  # fmt: skip
    tm.train_maddpg(scenario=cfg, maddpg_config=maddpg, out_dir=tmp_path, iterations=12,
                    eval_every=0, progress=False)  # fmt: skip
    actor = MADDPGPolicy(cfg, checkpoint=tmp_path / "checkpoint.pt").actor
    teacher = make_policy("least-slack", cfg)
    env = SwarmEnv(cfg, num_envs=8)
    obs = env.reset(seed=2_000_000)  # held-out episodes
    teacher.reset(8)
    agree = total = 0
    with torch.no_grad():
        for _ in range(cfg.horizon):
            x, amask, _ = actor.encode(obs)
            label = teacher.act(obs)
            decides = decision_mask(obs["free"], amask)
            agree += int((actor.padded_logits(x, amask).argmax(-1) == label)[decides].sum())
            total += int(decides.sum())
            obs, _, _, _ = env.step(label)
    assert total > 100 and agree / total >= 0.85, (agree, total)
    log = rows(tmp_path / "progress.csv")
    shares = [round((1 - i / 12) * 16) / 16 for i in range(12)]  # teacher envs of 16
    assert [float(r["bc/teacher_fraction"]) for r in log] == pytest.approx(shares, abs=1e-4)
    assert float(log[0]["bc/agreement"]) < float(log[-1]["bc/agreement"])


def test_imitation_steps_leave_the_actor_to_the_labels() -> None:
    """``maddpg_step(..., actor_step=False)``: the critic steps, the actor does not, and
    both targets still move towards their nets (the imitation phase's critic update)."""
    torch.manual_seed(0)
    n, k_pad = 3, 2
    actor = make_mlp_actor(MLPActorConfig(k_pad=k_pad))
    critic = make_q_critic(MLPCriticConfig(task_cap=4), ScenarioConfig(num_agents=n))
    nets = {"actor": actor, "critic": critic, "target_actor": copy.deepcopy(actor),
            "target_critic": copy.deepcopy(critic)}  # fmt: skip
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.1)  # the target lags the actor
    optims = {"actor": torch.optim.Adam(actor.parameters()),
              "critic": torch.optim.Adam(critic.parameters())}  # fmt: skip
    buf = ReplayBuffer(8, n, tm.local_dim(k_pad, False), k_pad, tm.state_dim(n, 4))
    gen = torch.Generator().manual_seed(0)
    buf.add({k: (torch.rand(8, *v.shape[1:], generator=gen) > 0.5).to(v.dtype)
             if v.dtype == torch.bool else torch.zeros(8, *v.shape[1:], dtype=v.dtype)
             for k, v in buf.data.items()})  # fmt: skip
    before = {k: copy.deepcopy(v.state_dict()) for k, v in nets.items()}
    terms = tm.maddpg_step(buf.sample(8, gen), nets, optims, k_pad, TINY_MADDPG, gen,
                           actor_step=False)  # fmt: skip
    assert "loss_value" in terms and "loss_policy" not in terms

    def moved(key: str) -> bool:
        state = nets[key].state_dict()
        return any(not torch.equal(v, before[key][name]) for name, v in state.items())

    assert not moved("actor") and moved("critic") and moved("target_actor")


def test_maddpg_imitation_settings_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="both or neither"):
        MADDPGConfig(bc_teacher="least-slack")
    with pytest.raises(ValueError, match="bc_lr"):
        MADDPGConfig(bc_lr=-1.0)
    bad = MADDPGConfig(num_envs=2, bc_teacher="hungarian", bc_iterations=1)
    with pytest.raises(ValueError, match="local, fixed allocator"):
        tm.train_maddpg(scenario=TINY, maddpg_config=bad, out_dir=tmp_path, iterations=1,
                        eval_every=0, progress=False)  # fmt: skip


def test_team_q_targets_the_teams_mean_reward() -> None:
    """``team_q``: each agent's TD target uses the mean of the step's rewards over the
    team, so agents with different own rewards get the same target (the default keeps
    each agent's own)."""
    from stagrl.algorithms.maddpg import critic_terms

    torch.manual_seed(0)
    n, k_pad = 3, 2
    actor = make_mlp_actor(MLPActorConfig(k_pad=k_pad))
    critic = make_q_critic(MLPCriticConfig(task_cap=4), ScenarioConfig(num_agents=n))
    buf = ReplayBuffer(4, n, tm.local_dim(k_pad, False), k_pad, tm.state_dim(n, 4))
    batch = {k: torch.zeros(4, *v.shape[1:], dtype=v.dtype) for k, v in buf.data.items()}
    batch["reward"] = torch.tensor([[3.0, 0.0, 0.0]]).expand(4, n).clone()
    batch["done"] = torch.ones(4, dtype=torch.bool)  # targets = rewards alone
    q = critic(batch["state"], torch.zeros(4, n, 7)).detach()
    own = critic_terms(batch, critic, actor, critic, k_pad, 0.99)
    team = critic_terms(batch, critic, actor, critic, k_pad, 0.99, team_q=True)
    assert float(own["loss_value"].detach()) == pytest.approx(
        float(((q - batch["reward"]) ** 2).mean())
    )
    assert float(team["loss_value"].detach()) == pytest.approx(float(((q - 1.0) ** 2).mean()))
    with pytest.raises(ValueError, match="team_q"):
        MADDPGConfig(team_q=1)

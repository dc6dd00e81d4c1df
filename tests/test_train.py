"""Training loop: checkpoints, resume, NaN guard, the learned policy, the CLI, and a probe
task that PPO must learn."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.algorithms import NonFiniteError, PPOConfig
from stagrl.cli import main
from stagrl.env import swarm_env
from stagrl.env.tasks import Episode
from stagrl.experiments import train as train_mod
from stagrl.experiments.evaluate import VALID_SEED
from stagrl.experiments.run_loop import RunConfig, evaluate_actor
from stagrl.experiments.train import (
    ABLATIONS,
    COLUMNS,
    Learner,
    apply_ablation,
    checkpoint_payload,
    save_checkpoint,
    train,
    train_seeds,
)
from stagrl.models import ActorConfig, CriticConfig, make_actor, make_critic
from stagrl.policies import POLICIES
from stagrl.policies.learned import (
    DEFAULT_CHECKPOINT,
    LearnedPolicy,
    repo_root,
    resolve_checkpoint,
)

TINY = ScenarioConfig(
    num_agents=3, arrival_rate=1.0, horizon=20, service_min=3.0, service_max=6.0,
    deadline_min=8.0, deadline_max=16.0, rate_profile="constant", world_size=800.0,
)  # fmt: skip
TINY_PPO = PPOConfig(num_envs=2, epochs=2, num_minibatches=2, chunk_length=5)


def fit(out: Path, iterations: int, resume: bool = False, engine: str = "decision", **kw):
    return train(
        scenario=TINY, ppo_config=TINY_PPO.replace(engine=engine), out_dir=out,
        iterations=iterations, resume=resume, progress=False, eval_every=2, eval_episodes=2, **kw,
    )  # fmt: skip


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def load(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


# ----------------------------------------------------------------- checkpoints and resume
def test_run_writes_checkpoint_and_csv(tmp_path: Path) -> None:
    result = fit(tmp_path, 3)
    assert result["iteration"] == 3 and result["env_steps"] == 3 * 2 * TINY.horizon
    data = load(tmp_path / "checkpoint.pt")
    assert data["iteration"] == 3 and data["algo"] == "stagrl" and data["seed"] == 0
    assert data["scenario"] == TINY.to_dict() and data["ppo"] == TINY_PPO.to_dict()
    assert data["actor_config"] == ActorConfig().to_dict()
    assert data["stagrl_version"] and data["value_norm"]["count"] > 0
    assert {"actor", "critic", "actor_optim", "critic_optim", "rng", "wall_s"} <= set(data)
    table = rows(tmp_path / "progress.csv")
    assert [r["iteration"] for r in table] == ["1", "2", "3"]
    assert set(COLUMNS) <= set(table[0])
    assert table[0]["eval/tcr"] == "" and table[1]["eval/acr"] != ""  # every 2 and at the end
    assert table[2]["eval/acr"] != ""
    assert all(math.isfinite(float(r["loss/value"])) for r in table)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("engine", ["decision", "step"])
def test_resume_continues_exactly(tmp_path: Path, engine: str) -> None:
    fit(tmp_path / "a", 2, engine=engine)
    fit(tmp_path / "a", 3, resume=True, engine=engine)
    fit(tmp_path / "b", 3, engine=engine)
    a, b = load(tmp_path / "a" / "checkpoint.pt"), load(tmp_path / "b" / "checkpoint.pt")
    assert a["iteration"] == b["iteration"] == 3
    assert a["env_steps"] == b["env_steps"]
    for key in ("actor", "critic"):
        for name, tensor in a[key].items():
            assert torch.equal(tensor, b[key][name]), f"{key}.{name}"
    steps = [s["step"] for s in a["actor_optim"]["state"].values()]
    assert steps and all(float(s) == 3 * TINY_PPO.epochs * TINY_PPO.num_minibatches for s in steps)
    assert a["value_norm"] == b["value_norm"]
    ra, rb = rows(tmp_path / "a" / "progress.csv"), rows(tmp_path / "b" / "progress.csv")
    assert [r["iteration"] for r in ra] == ["1", "2", "3"]
    for key in ("loss/policy", "loss/value", "approx_kl", "tcr"):
        assert [r[key] for r in ra] == [r[key] for r in rb], key


def test_lr_anneal_falls_linearly_and_resumes_exactly(tmp_path: Path) -> None:
    # PPOConfig.lr_anneal_steps: the update after s env-steps runs at lr * (1 - s / steps);
    # the schedule's clock is the env-step count, so a resumed run follows it exactly
    per_iteration = TINY_PPO.num_envs * TINY.horizon
    cfg = TINY_PPO.replace(lr_anneal_steps=4 * per_iteration, lr=1e-3, critic_lr=2e-3)

    def run(out: Path, iterations: int, resume: bool = False) -> dict:
        train(scenario=TINY, ppo_config=cfg, out_dir=out, iterations=iterations,
              resume=resume, progress=False, eval_every=0)  # fmt: skip
        return load(out / "checkpoint.pt")

    run(tmp_path / "a", 2)
    a, b = run(tmp_path / "a", 3, resume=True), run(tmp_path / "b", 3)
    for name, tensor in a["actor"].items():
        assert torch.equal(tensor, b["actor"][name]), name
    # the third update ran after 2 of the 4 annealing iterations: half the base rates
    assert a["actor_optim"]["param_groups"][0]["lr"] == pytest.approx(0.5e-3)
    assert a["critic_optim"]["param_groups"][0]["lr"] == pytest.approx(1e-3)
    plugin = train_mod.PPOTrainer()
    plugin.cfg = cfg
    assert plugin.learning_rates(0) == (1e-3, 2e-3)
    assert plugin.learning_rates(8 * per_iteration) == (0.0, 0.0)
    plugin.cfg = TINY_PPO
    assert plugin.learning_rates(10**9) == (TINY_PPO.lr, TINY_PPO.critic_lr)


def test_keep_best_writes_the_best_validation_checkpoint_and_resumes_exactly(tmp_path) -> None:
    # RunConfig.keep_best: best.pt is the snapshot of the evaluation with the highest TCR on
    # the validation episodes (eval_seed); a resumed run selects the same one
    valid = {"eval_seed": VALID_SEED, "keep_best": True}
    fit(tmp_path / "a", 2, **valid)  # the same evaluations as a straight run (every 2)
    fit(tmp_path / "a", 6, resume=True, **valid)
    fit(tmp_path / "b", 6, **valid)
    # a resume that would select on other validation episodes is refused, nothing written
    saved = [(tmp_path / "a" / f).read_bytes() for f in ("checkpoint.pt", "best.pt")]
    with pytest.raises(ValueError, match="selected with eval_seed"):
        fit(tmp_path / "a", 8, resume=True, keep_best=True, eval_seed=VALID_SEED + 1)
    with pytest.raises(ValueError, match="selected with eval_cells"):
        fit(tmp_path / "a", 8, resume=True, eval_cells=[(4, 0.2)], **valid)
    assert [(tmp_path / "a" / f).read_bytes() for f in ("checkpoint.pt", "best.pt")] == saved
    table = rows(tmp_path / "b" / "progress.csv")
    evals = [(float(r["eval/tcr"]), int(r["iteration"])) for r in table if r["eval/tcr"]]
    tcr, first = max(evals, key=lambda x: (x[0], -x[1]))  # the first of the best
    a, b = load(tmp_path / "a" / "best.pt"), load(tmp_path / "b" / "best.pt")
    assert b["iteration"] == b["best"]["iteration"] == first
    assert b["best"]["eval_tcr"] == pytest.approx(tcr, rel=1e-4)
    assert b["best"]["eval_seed"] == VALID_SEED
    assert a["best"] == b["best"] and load(tmp_path / "b" / "checkpoint.pt")["best"] == b["best"]
    for name, tensor in a["actor"].items():
        assert torch.equal(tensor, b["actor"][name]), name
    # it loads as a learned policy, and its evaluation is the one it was selected on
    policy = LearnedPolicy(TINY, checkpoint=tmp_path / "b" / "best.pt")
    again = evaluate_actor(policy.actor, TINY, 2, VALID_SEED)
    assert again["tcr"] == b["best"]["eval_tcr"]
    # the tables' test episodes and the training seeds are refused for selection
    with pytest.raises(ValueError, match="validation eval_seed"):
        RunConfig(keep_best=True)
    with pytest.raises(ValueError, match="eval_seed must be"):
        RunConfig(eval_seed=5)
    with pytest.raises(ValueError, match="needs evaluations"):
        RunConfig(keep_best=True, eval_seed=VALID_SEED, eval_every=0)
    assert main(["train", "stagrl", "--out", str(tmp_path / "c"), "--keep-best",
                 "--iterations", "1"]) == 2  # fmt: skip
    assert not (tmp_path / "c").exists()


def test_keep_best_can_select_on_completed_over_arrived(tmp_path) -> None:
    # RunConfig.select_on = "completion_rate": best.pt is the evaluation with the highest
    # completed/arrived; a resume that would select on TCR instead is refused
    valid = {"eval_seed": VALID_SEED, "keep_best": True}
    fit(tmp_path / "a", 6, select_on="completion_rate", **valid)
    table = rows(tmp_path / "a" / "progress.csv")
    evals = [(float(r["eval/completion_rate"]), int(r["iteration"]))
             for r in table if r["eval/completion_rate"]]  # fmt: skip
    rate, first = max(evals, key=lambda x: (x[0], -x[1]))
    best = load(tmp_path / "a" / "best.pt")["best"]
    assert best["iteration"] == first and best["select_on"] == "completion_rate"
    assert best["eval_completion_rate"] == pytest.approx(rate, rel=1e-4)
    assert "eval_tcr" not in best
    saved = (tmp_path / "a" / "best.pt").read_bytes()
    with pytest.raises(ValueError, match="selected with select_on 'completion_rate', not 'tcr'"):
        fit(tmp_path / "a", 8, resume=True, **valid)
    assert (tmp_path / "a" / "best.pt").read_bytes() == saved
    with pytest.raises(ValueError, match="select_on must be one of"):
        RunConfig(keep_best=True, eval_seed=VALID_SEED, select_on="return")
    assert main(["train", "stagrl", "--out", str(tmp_path / "c"), "--select-on", "art",
                 "--iterations", "1"]) == 2  # fmt: skip
    assert not (tmp_path / "c").exists()


def test_resume_drops_csv_rows_past_the_checkpoint(tmp_path: Path) -> None:
    fit(tmp_path, 1)
    with (tmp_path / "progress.csv").open("a", newline="") as fh:
        fh.write("2," + ",".join("0" for _ in COLUMNS[1:]) + "\n")  # written, never saved
    fit(tmp_path, 2, resume=True)
    assert [r["iteration"] for r in rows(tmp_path / "progress.csv")] == ["1", "2"]


def test_resume_and_fresh_start_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="checkpoint .* not found"):
        fit(tmp_path, 1, resume=True)
    fit(tmp_path, 1)
    with pytest.raises(ValueError, match="already holds a run"):
        fit(tmp_path, 2)
    with pytest.raises(ValueError, match="another scenario: num_agents=4"):
        train(scenario=TINY.replace(num_agents=4), ppo_config=TINY_PPO, out_dir=tmp_path,
              iterations=2, resume=True, progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="seed 0, got seed 1"):
        fit(tmp_path, 2, resume=True, seed=1)
    with pytest.raises(ValueError, match="iterations must be a positive integer"):
        fit(tmp_path, 0, resume=True)


@pytest.mark.parametrize("engine,update", [("decision", "decision_update"), ("step", "ppo_update")])
def test_nan_guard_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch, engine, update):
    fit(tmp_path, 1, engine=engine)
    real_update = getattr(train_mod, update)

    def poisoned(*args, **kwargs):
        stats = real_update(*args, **kwargs)
        actor = args[1]
        with torch.no_grad():
            actor.w_a.weight[0, 0] = math.nan
        return stats

    monkeypatch.setattr(train_mod, update, poisoned)
    with pytest.raises(NonFiniteError, match=r"parameter actor\.w_a\.weight") as err:
        fit(tmp_path, 3, resume=True, engine=engine)
    assert isinstance(err.value, ValueError) and "\n" not in str(err.value)
    data = load(tmp_path / "checkpoint.pt")
    assert data["iteration"] == 1
    assert all(torch.isfinite(t).all() for t in data["actor"].values())
    assert [r["iteration"] for r in rows(tmp_path / "progress.csv")] == ["1"]
    LearnedPolicy(TINY, checkpoint=tmp_path / "checkpoint.pt")  # still loadable


# ----------------------------------------------------------------- the learned policy
def _saved_actor(path: Path, **actor_kw) -> torch.nn.Module:
    torch.manual_seed(3)
    actor, critic = make_actor(ActorConfig(**actor_kw)), make_critic(None, TINY)
    for p in actor.parameters():  # move away from the near-uniform initial policy
        p.data.add_(torch.randn_like(p) * 0.3)
    learner = Learner(
        actor, critic, torch.optim.Adam(actor.parameters()), torch.optim.Adam(critic.parameters()),
        train_mod.ValueNormalizer(), torch.Generator(),
    )  # fmt: skip
    configs = {
        "algo": "stagrl", "seed": 0, "scenario": TINY.to_dict(), "ppo": TINY_PPO.to_dict(),
        "actor_config": actor.cfg.to_dict(), "critic_config": CriticConfig().to_dict(),
    }  # fmt: skip
    save_checkpoint(checkpoint_payload(configs, learner, 0, 0, 0.0), path)
    return actor


def _episode_actions(policy, config: ScenarioConfig, seed: int = 4) -> list[torch.Tensor]:
    env = SwarmEnv(config, num_envs=3)
    obs = env.reset(seed=seed)
    policy.reset(3)
    out = []
    for _ in range(config.horizon):
        out.append(policy.act(obs))
        obs, _, _, _ = env.step(out[-1])
    return out


def test_checkpoint_round_trip_gives_same_actions(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    actor = _saved_actor(path)
    loaded = LearnedPolicy(TINY, checkpoint=str(path))
    live = LearnedPolicy.from_actor(TINY, actor)
    a, b = _episode_actions(loaded, TINY), _episode_actions(live, TINY)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert sum(int((x > 0).sum()) for x in a) > 0  # it does take tasks
    # the recurrent state matters: a fresh state every step gives other actions somewhere
    forgetful = LearnedPolicy(TINY, checkpoint=path)
    forgetful_actions = []
    env = SwarmEnv(TINY, num_envs=3)
    obs = env.reset(seed=4)
    for x in a:
        forgetful.reset(3)
        forgetful_actions.append(forgetful.act(obs))
        obs, _, _, _ = env.step(x)
    assert any(not torch.equal(x, y) for x, y in zip(a, forgetful_actions, strict=True))


def test_learned_policy_is_zero_shot_for_other_sizes(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    _saved_actor(path)
    policy = LearnedPolicy(TINY, checkpoint=path)
    for config in (TINY.replace(num_agents=7), TINY.replace(arrival_rate=3.0)):
        policy.cfg = config
        actions = _episode_actions(policy, config)
        assert actions[0].shape == (3, config.num_agents)


def test_learned_policy_rejects_bad_checkpoints(tmp_path: Path) -> None:
    def fails(path, match):
        with pytest.raises(ValueError, match=match) as err:
            LearnedPolicy(TINY, checkpoint=path)
        assert "\n" not in str(err.value)

    fails(tmp_path / "missing.pt", "not found")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    fails(garbage, "corrupt")
    good = tmp_path / "good.pt"
    _saved_actor(good)
    data = load(good)
    for change, match in (
        ({"algo": "mappo"}, "for algorithm 'mappo', not 'stagrl'"),
        ({"obs_layout": {**data["obs_layout"], "tasks": 4}}, "observation layout"),
        ({"format": "other"}, "not a stagrl-checkpoint"),
        ({"actor_config": {**data["actor_config"], "gate": False}}, "does not match its actor"),
    ):
        bad = tmp_path / "bad.pt"
        torch.save({**data, **change}, bad)
        fails(bad, match)


def test_default_checkpoint_resolves_against_repo_root() -> None:
    assert (repo_root() / "pyproject.toml").is_file()
    assert resolve_checkpoint(None) == repo_root() / DEFAULT_CHECKPOINT
    assert POLICIES["stagrl"] is LearnedPolicy and LearnedPolicy.mode == "local"
    assert LearnedPolicy.available() == (repo_root() / DEFAULT_CHECKPOINT).is_file()


# ----------------------------------------------------------------- configuration helpers
def test_ablations_and_seeds() -> None:
    assert apply_ablation("stagrl", "no-gate")[0].gate is False
    assert apply_ablation("stagrl", "standard-gcn")[1].beta == 0.0
    assert apply_ablation("stagrl", "no-edges")[0].edge_features is False
    assert apply_ablation("stagrl", "zero-padding")[0].masking is False
    assert apply_ablation("stagrl", None) == (ActorConfig(), CriticConfig())
    assert apply_ablation("stagrl", "no-intent")[0].intent is False
    assert set(ABLATIONS) == {"no-gate", "standard-gcn", "no-edges", "zero-padding", "no-intent"}
    with pytest.raises(ValueError, match="unknown ablation 'nope'"):
        apply_ablation("stagrl", "nope")
    with pytest.raises(ValueError, match="unknown algorithm 'nope'"):
        apply_ablation("nope", None)
    assert train_seeds(0, 0, 4) == [0, 1, 2, 3] and train_seeds(2, 3, 4)[0] == 20_012
    assert max(train_seeds(99, 10**6, 8)) < 1_000_000


# ----------------------------------------------------------------- CLI
def test_cli_train_and_resume(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    base = ["train", "stagrl", "--agents", "3", "--set", "horizon=10", "--num-envs", "2",
            "--ppo", "epochs=1", "--eval-every", "1", "--eval-episodes", "2", "--no-progress",
            "--out", str(out)]  # fmt: skip
    assert main([*base, "--iterations", "1"]) == 0
    assert "iteration 1" in capsys.readouterr().out
    # resume without repeating the options: they come from the checkpoint
    assert main(["train", "stagrl", "--out", str(out), "--iterations", "2", "--resume",
                 "--no-progress"]) == 0  # fmt: skip
    assert load(out / "checkpoint.pt")["iteration"] == 2
    capsys.readouterr()
    for argv, match in (
        ([*base, "--iterations", "3", "--resume", "--agents", "4"], "another scenario"),
        ([*base, "--iterations", "3"], "already holds a run"),
        ([*base, "--iterations", "0", "--resume"], "--iterations must be > 0"),
        ([*base, "--ablation", "nope"], "unknown ablation"),
        (["train", "nope", "--out", str(out)], "unknown algorithm"),
        ([*base, "--minutes", "1", "--iterations", "2"], "not allowed with argument"),
        ([*base, "--ppo", "lr=-1"], "lr must be a number > 0"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("stagrl: error:") and match in err and err.count("\n") == 1


# ----------------------------------------------------------------- a probe task to learn
# One agent, two tasks in view at t = 0: the urgent one (task id 0) expires unless it is
# served first; the other can wait. Which one is nearer changes from episode to episode, so
# the policy has to read the deadlines.
PROBE = ScenarioConfig(
    num_agents=1, arrival_rate=0.0, rate_profile="constant", horizon=50, world_size=1000.0,
    obs_radius=400.0, deadline_min=14.0, deadline_max=45.0, service_min=10.0,
    service_max=10.0, w_exp=5.0,
)  # fmt: skip


def probe_episode(cfg: ScenarioConfig, seed: int) -> Episode:
    rng = np.random.default_rng(seed)
    home = np.array([[500.0, 500.0]])
    angle = rng.uniform(0, 2 * np.pi) + np.array([0.0, rng.uniform(0.5 * np.pi, 1.5 * np.pi)])
    dist = rng.uniform(120.0, 180.0, 2)
    pos = home + dist[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
    deadline = np.array([cfg.deadline_min, cfg.deadline_max])  # task 0 is the urgent one
    return Episode(seed, home, np.zeros(2), pos, deadline, np.full(2, cfg.service_min))


def p_urgent(actor: torch.nn.Module, episodes: int = 64) -> float:
    """Mean probability of choosing the urgent task at t = 0 on held-out episodes."""
    env = SwarmEnv(PROBE, num_envs=episodes)
    obs = env.reset(seed=1_000_000)
    with torch.no_grad():
        logits, _, _ = actor(obs, actor.initial_state(episodes, 1))
    probs = torch.softmax(logits, -1)[:, 0, 1:]  # [E, K]
    return float((probs * (obs["task_id"][:, 0] == 0)).sum(-1).mean())


@pytest.mark.parametrize(
    ("engine", "reward"), [("decision", "paper"), ("step", "paper"), ("decision", "tcr")]
)
def test_ppo_learns_the_probe_task(tmp_path: Path, monkeypatch, engine: str, reward: str) -> None:
    monkeypatch.setattr(swarm_env, "sample_episode", probe_episode)
    probe = PROBE.replace(reward=reward)
    # the probe is as intended: urgent first completes both tasks, the other order one
    env = SwarmEnv(PROBE, num_envs=2)
    obs = env.reset(seed=1)
    first = torch.stack([(obs["task_id"][e, 0] == e).nonzero()[0, 0] + 1 for e in range(2)])
    actions = first.view(2, 1)
    for _ in range(PROBE.horizon):
        obs, _, _, info = env.step(actions)
        mask = obs["task_mask"]  # [E, 1, K]; then take whatever is left
        actions = mask[..., 0].long() if mask.shape[-1] else torch.zeros(2, 1, dtype=torch.long)
    assert info["episode"]["completed"].tolist() == [2.0, 1.0]

    torch.manual_seed(0)
    assert p_urgent(make_actor()) < 0.6  # untrained: about 1/3
    cfg = PPOConfig(num_envs=32, epochs=4, num_minibatches=2, engine=engine)
    train(scenario=probe, ppo_config=cfg, out_dir=tmp_path, iterations=50, eval_every=0,
          progress=False)  # fmt: skip
    learned = LearnedPolicy(probe, checkpoint=tmp_path / "checkpoint.pt")
    assert p_urgent(learned.actor) > 0.9


def test_sigterm_writes_the_last_iteration_and_resume_matches_a_straight_run(tmp_path) -> None:
    import signal
    import subprocess
    import sys
    import time

    def argv(out: Path, iterations: int, *extra: str) -> list[str]:
        return [sys.executable, "-m", "stagrl.cli", "--threads", "1", "train", "stagrl",
                "--agents", "3", "--set", "horizon=10", "--num-envs", "2", "--ppo", "epochs=1",
                "--eval-every", "0", "--out", str(out), "--iterations", str(iterations),
                *extra]  # fmt: skip

    killed = tmp_path / "killed"
    proc = subprocess.Popen(argv(killed, 100_000), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    progress = killed / "progress.csv"
    deadline = time.monotonic() + 120
    # three rows: the row of iteration k is written before its snapshot is taken, so a
    # signal between the two saves k - 1 (resume drops the row past the checkpoint); the
    # third row means iteration 2's snapshot exists
    while time.monotonic() < deadline and (
        not progress.exists() or len(progress.read_text().splitlines()) < 4
    ):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted" in err
    done = load(killed / "checkpoint.pt")["iteration"]
    assert done >= 2
    # resumed to done + 1 iterations: the same weights as a straight run of done + 1
    resumed = subprocess.run(argv(killed, done + 1, "--resume"), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    straight = subprocess.run(argv(tmp_path / "straight", done + 1), capture_output=True,
                              text=True)  # fmt: skip
    assert straight.returncode == 0, straight.stderr
    a, b = load(killed / "checkpoint.pt"), load(tmp_path / "straight" / "checkpoint.pt")
    assert a["iteration"] == b["iteration"] == done + 1
    for key in ("actor", "critic"):
        for name, tensor in a[key].items():
            assert torch.equal(tensor, b[key][name]), f"{key}.{name}"
    config = json.loads((killed / "config.json").read_text())
    assert config["seed"] == 0 and config["ppo"]["epochs"] == 1 and config["stagrl_version"]


def test_imitation_phase_reproduces_its_teacher_on_held_out_observations(tmp_path) -> None:
    """Behaviour cloning from least-slack (DAgger mixing): the actor's most likely action
    equals the teacher's at >= 85 % of the decisions of held-out episodes."""
    from stagrl.algorithms.decisions import decision_mask
    from stagrl.policies import make_policy

    cfg = ScenarioConfig(num_agents=6, arrival_rate=0.3, horizon=120)
    ppo = PPOConfig(num_envs=16, bc_teacher="least-slack", bc_iterations=16, epochs=8)
    train(scenario=cfg, ppo_config=ppo, out_dir=tmp_path, iterations=16, eval_every=0,
          progress=False)  # fmt: skip
    actor = LearnedPolicy(cfg, checkpoint=tmp_path / "checkpoint.pt").actor
    teacher = make_policy("least-slack", cfg)
    env = SwarmEnv(cfg, num_envs=8)
    obs = env.reset(seed=2_000_000)
    state = actor.initial_state(8, cfg.num_agents)  # held-out episodes
    reset = torch.ones(8, dtype=torch.bool)
    agree = total = 0
    with torch.no_grad():
        for _ in range(cfg.horizon):
            logits, state, _ = actor(obs, state, reset)
            label = teacher.act(obs)
            decides = decision_mask(obs)
            agree += int((logits.argmax(-1) == label)[decides].sum())
            total += int(decides.sum())
            obs, _, _, _ = env.step(label)
            reset = torch.zeros(8, dtype=torch.bool)
    assert total > 100 and agree / total >= 0.85, (agree, total)
    progress = (tmp_path / "progress.csv").read_text()
    assert "bc/agreement" in progress.splitlines()[0]


def test_imitation_needs_a_local_fixed_teacher(tmp_path) -> None:
    with pytest.raises(ValueError, match="both or neither"):
        PPOConfig(bc_teacher="least-slack")
    ppo = PPOConfig(num_envs=2, bc_teacher="hungarian", bc_iterations=1)
    with pytest.raises(ValueError, match="local, fixed allocator"):
        train(scenario=ScenarioConfig(num_agents=2, horizon=5), ppo_config=ppo,
              out_dir=tmp_path, iterations=1, eval_every=0, progress=False)  # fmt: skip


def test_generalist_draws_each_iterations_cell_from_the_ranges(tmp_path) -> None:
    """``agents_range`` / ``rate_range``: iteration i's N and lambda are a pure function of
    (seed, i), inside the ranges; they are recorded and a resume keeps them."""
    import json

    from stagrl.experiments.run_loop import draw_cell

    base = ScenarioConfig(num_agents=6, arrival_rate=0.3, horizon=20)
    ranges = {"agents": [4, 9], "rate": [0.2, 0.5]}
    cells = [draw_cell(base, ranges, 0, it) for it in range(30)]
    assert cells == [draw_cell(base, ranges, 0, it) for it in range(30)]
    assert all(4 <= c.num_agents <= 9 and 0.2 <= c.arrival_rate <= 0.5 for c in cells)
    assert len({c.num_agents for c in cells}) >= 4 and cells != [draw_cell(base, ranges, 1, 0)]
    ppo = PPOConfig(num_envs=2, epochs=1)
    train(scenario=base, ppo_config=ppo, out_dir=tmp_path, iterations=2, eval_every=0,
          progress=False, agents_range=(4, 9), rate_range=(0.2, 0.5))  # fmt: skip
    assert json.loads((tmp_path / "config.json").read_text())["ranges"] == ranges
    train(scenario=base, ppo_config=ppo, out_dir=tmp_path, iterations=3, eval_every=0,
          progress=False, resume=True)  # fmt: skip
    with pytest.raises(ValueError, match="trained with ranges"):
        train(scenario=base, ppo_config=ppo, out_dir=tmp_path, iterations=4, eval_every=0,
              progress=False, resume=True, agents_range=(5, 9))  # fmt: skip


@pytest.mark.parametrize("name", sorted(train_mod.RECIPES))
def test_every_recipe_builds_valid_configs(name: str) -> None:
    # a recipe is field changes to each config: all must be accepted together, and an
    # imitation teacher must be a registered local rule
    chosen = train_mod.recipe(name)
    ScenarioConfig().replace(**chosen.scenario)
    ppo = PPOConfig(**chosen.ppo)
    ActorConfig(**chosen.actor)
    CriticConfig(**chosen.critic)
    if ppo.bc_teacher:
        assert POLICIES[ppo.bc_teacher].mode == "local"
    with pytest.raises(ValueError, match="unknown recipe"):
        train_mod.recipe(name + "-nope")


def test_eval_cells_average_the_cells_and_select_on_the_mean(tmp_path) -> None:
    # RunConfig.eval_cells: every evaluation runs on each cell; eval/* is the mean over the
    # cells, keep_best selects on it and records the cells
    cells = ((3, 1.0), (4, 0.5))
    fit(tmp_path, 2, eval_seed=VALID_SEED, keep_best=True, eval_cells=cells)
    row = rows(tmp_path / "progress.csv")[-1]
    policy = LearnedPolicy(TINY, checkpoint=tmp_path / "checkpoint.pt")
    each = [
        evaluate_actor(policy.actor, TINY.replace(num_agents=n, arrival_rate=r), 2, VALID_SEED)
        for n, r in cells
    ]
    for key in ("tcr", "completion_rate"):
        mean = np.mean([e[key] for e in each])
        assert float(row[f"eval/{key}"]) == pytest.approx(mean, rel=1e-4)
    best = load(tmp_path / "best.pt")["best"]
    assert best["eval_cells"] == [[3, 1.0], [4, 0.5]]
    assert best["eval_tcr"] == pytest.approx(float(row["eval/tcr"]), rel=1e-4)
    for bad in ((), ((0, 0.5),), ((3.5, 0.5),), ((3, -1.0),), ((3,),)):
        with pytest.raises(ValueError, match="eval_cells must be"):
            RunConfig(eval_cells=bad)
    assert main(["train", "stagrl", "--out", str(tmp_path / "c"), "--eval-cell", "0", "0.5",
                 "--iterations", "1"]) == 2  # fmt: skip
    assert not (tmp_path / "c").exists()

"""The BenchMARL task stagrl/swarm: registration, specs, metric logging, a tiny MAPPO run."""

from __future__ import annotations

import csv
import json
import pickle
import warnings
from pathlib import Path

import pytest
import torch

from stagrl import cli
from stagrl.env.torchrl import GROUP, SwarmTorchRLEnv
from stagrl.experiments import benchmarl as bm

warnings.filterwarnings("ignore", module="benchmarl")

TINY = {"num_agents": 4, "horizon": 50, "max_obs_tasks": 4, "max_global_tasks": 16}


def test_registered_like_benchmarls_own_tasks() -> None:
    import benchmarl.environments as envs
    from hydra.core.config_store import ConfigStore

    bm.register()
    bm.register()  # idempotent
    assert envs.tasks.count(bm.StagrlTask) == 1
    assert envs.task_config_registry["stagrl/swarm"] is bm.StagrlTask.SWARM
    assert envs._task_class_registry["stagrl_swarm"] is bm.TaskConfig
    node = ConfigStore.instance().load("task/stagrl_swarm_config.yaml")
    assert node.node["preset"] == "paper-n30-l0.6"
    task = bm.StagrlTask.SWARM.get_from_yaml()
    assert isinstance(task, bm.StagrlClass)
    assert task.config == bm.TaskConfig().__dict__
    assert bm.scenario_of(task.config).num_agents == 30


def test_task_specs_follow_benchmarl_conventions() -> None:
    task = bm.StagrlTask.SWARM.get_task(config={**bm.TaskConfig().__dict__, **TINY})
    env = task.get_env_fun(num_envs=3, continuous_actions=False, seed=5, device="cpu")()
    assert isinstance(env, SwarmTorchRLEnv) and env.batch_size == torch.Size([3])
    assert env.sim._next_seed == 5
    assert task.group_map(env) == {GROUP: [f"uav_{i}" for i in range(4)]}
    assert task.max_steps(env) == 50
    assert list(task.observation_spec(env)[GROUP].keys()) == ["observation"]
    assert list(task.action_mask_spec(env)[GROUP].keys()) == ["action_mask"]
    assert list(task.info_spec(env)[GROUP].keys()) == ["info"]
    assert list(task.state_spec(env).keys()) == ["state"]
    assert list(task.action_spec(env)[GROUP].keys()) == ["action"]
    assert task.observation_spec(env)[GROUP, "observation"].shape == (4, 6 + 12 * 4)
    assert not task.supports_continuous_actions() and task.supports_discrete_actions()
    with pytest.raises(ValueError, match="unknown stagrl/swarm task option"):
        bm.scenario_of({"nosuch": 1})
    with pytest.raises(ValueError, match="unknown scenario preset"):
        bm.scenario_of({"preset": "nope"})


def test_log_info_means_over_ended_episodes() -> None:
    env = SwarmTorchRLEnv(bm.scenario_of(TINY), num_envs=2, max_obs_tasks=4, seed=0)
    rollout = env.rollout(50, break_when_any_done=False)  # one whole episode per env
    logged = bm.StagrlClass.log_info(rollout)
    info = rollout.get(("next", "info"))[:, -1]
    assert logged["collection/episode/episodes"] == 2.0
    assert logged["collection/episode/acr"] == pytest.approx(
        float(info.get("episode_acr").double().mean())
    )
    assert bm.StagrlClass.log_info(rollout[:, :10]) == {}  # nothing ended yet


@pytest.mark.parametrize("algorithm", ["mappo", "qmix"])  # on- and off-policy
def test_tiny_run_end_to_end(
    algorithm: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    argv = ["benchmarl", "--out", str(out), "--agents", "4", "--horizon", "50"]
    argv += ["--algorithm", algorithm, "--experiment", "off_policy_n_optimizer_steps=2"]
    argv += ["--max-obs-tasks", "4", "--max-global-tasks", "16", "--num-envs", "4"]
    argv += ["--frames", "400", "--eval-episodes", "6"]
    loggers = ["csv"] if algorithm == "mappo" else ["csv", "tensorboard"]
    assert cli.main([*argv, "--loggers", *loggers]) == 0, capsys.readouterr().err
    result = json.loads((out / "result.json").read_text())
    assert result["frames"] == 400 and result["iterations"] == 2
    assert result["eval_episodes"] == 6 and result["eval_seeds"] == [1_000_000, 1_000_005]
    assert result["algorithm"] == f"benchmarl-{algorithm}"
    assert result["metrics"]["acr"]["n"] == 6 and result["metrics_sampled"]["acr"]["n"] == 6
    said = capsys.readouterr().out
    assert "held-out (6 episodes, argmax)" in said and "held-out (6 episodes, sampled)" in said
    assert result["loggers"] == loggers
    assert bool(list(out.glob("*/*/events.out.tfevents.*"))) == ("tensorboard" in loggers)
    scalars = next(out.glob("*/*/scalars"))
    for name in ("collection_episode_tcr", "collection_info_episode_tcr", "eval_episode_tcr"):
        rows = list(csv.reader(open(scalars / f"{name}.csv")))
        assert rows, name
    (checkpoint,) = out.glob("*/checkpoints/checkpoint_400.pt")  # BenchMARL's, at the end
    # BenchMARL's config.pkl is never unpickled: a crafted one changes nothing
    marker = tmp_path / "pwned"
    (checkpoint.parent.parent / "config.pkl").write_bytes(pickle.dumps(_Payload(marker)))
    # reloaded, the checkpoint scores what the run scored
    again = ["benchmarl", "--out", str(tmp_path / "eval"), "--eval-episodes", "6"]
    assert cli.main([*again, "--evaluate-checkpoint", str(checkpoint)]) == 0
    reloaded = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert reloaded["frames"] == 400 and reloaded["task"] == result["task"]
    assert reloaded["metrics"] == result["metrics"]
    assert reloaded["metrics_sampled"] == result["metrics_sampled"]
    assert not marker.exists()


class _Payload:
    """Unpickling this creates ``path``: a stand-in for code an attacker would run."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def _run_folder(tmp_path: Path, config_pkl: bytes, run_json: str | None = None) -> Path:
    folder = tmp_path / "crafted" / "mappo_stagrl_run"
    (folder / "checkpoints").mkdir(parents=True)
    (folder / "config.pkl").write_bytes(config_pkl)
    if run_json is not None:
        (folder / bm.RUN_FILE).write_text(run_json)
    checkpoint = folder / "checkpoints" / "checkpoint_400.pt"
    torch.save({"state": {"total_frames": 400}}, checkpoint)
    return checkpoint


RECORD = {
    "format": bm.RUN_FORMAT,
    "algorithm": "mappo",
    "task": {**bm.TaskConfig().__dict__, **TINY},
    "seed": 0,
    "frames_per_batch": 200,
    "num_envs": 4,
}


@pytest.mark.parametrize(
    ("config_pkl", "run_json", "needle"),
    [
        ("payload", None, "not in a stagrl benchmarl run folder"),
        (b"", None, "BenchMARL's config.pkl is never loaded"),
        ("payload", "{not json", "is not valid JSON"),
        ("payload", json.dumps({**RECORD, "format": "x"}), "not a stagrl BenchMARL run record"),
        ("payload", json.dumps({**RECORD, "algorithm": "maddpg"}), "unknown algorithm"),
        ("payload", json.dumps({**RECORD, "seed": "os.system"}), "seed must be"),
        ("payload", json.dumps({**RECORD, "task": {"nosuch": 1}}), "unknown stagrl/swarm"),
        ("payload", json.dumps(RECORD), "does not fit the run"),  # a .pt of another run
    ],
)
def test_foreign_config_pickle_never_runs(
    config_pkl, run_json, needle, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "pwned"
    data = pickle.dumps(_Payload(marker)) if config_pkl == "payload" else config_pkl
    checkpoint = _run_folder(tmp_path, data, run_json)
    argv = ["benchmarl", "--out", str(tmp_path / "eval"), "--eval-episodes", "2"]
    rc = cli.main([*argv, "--evaluate-checkpoint", str(checkpoint)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert needle in err
    assert not marker.exists()


def test_crafted_checkpoint_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "pwned"
    checkpoint = _run_folder(tmp_path, b"", json.dumps(RECORD))
    checkpoint.write_bytes(pickle.dumps(_Payload(marker)))  # a raw pickle as the .pt
    argv = ["benchmarl", "--out", str(tmp_path / "eval"), "--evaluate-checkpoint", str(checkpoint)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "is not a loadable checkpoint" in err and len(err.strip().splitlines()) == 1
    assert not marker.exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--preset", "nope"], "unknown scenario preset 'nope'"),
        (["--agents", "0"], "num_agents must be a positive integer"),
        (["--frames", "0"], "--frames must be a positive integer"),
        (["--max-obs-tasks", "0"], "max_obs_tasks must be a positive integer"),
        (["--evaluate-checkpoint", "no/such.pt"], "checkpoint no/such.pt does not exist"),
        (["--algorithm", "maddpg"], "--algorithm must be a discrete-action BenchMARL"),
        (["--algorithm", "nope"], "--algorithm must be a discrete-action BenchMARL"),
        (["--loggers", "nope"], "unknown logger 'nope'"),
        (["--experiment", "save_folder=x"], "--experiment save_folder: not an ExperimentConfig"),
        (["--experiment", "nosuch=1"], "--experiment nosuch: not an ExperimentConfig"),
        (["--experiment", "lr=fast"], "--experiment lr='fast': expected float"),
        (["--experiment", "off_policy_n_optimizer_steps=1.5"], "expected int, as the default 1000"),
        (["--experiment", "lr"], "--experiment expects key=value"),
    ],
)
def test_cli_bad_input_is_one_line(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = cli.main(["benchmarl", "--out", str(tmp_path / "x"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith("stagrl: error: ") and needle in err


def test_benchmarls_own_command_finds_the_type_checked_task() -> None:
    """What ``python -m benchmarl.run task=stagrl/swarm algorithm=...`` composes: the task
    yaml found through the hydra search-path plugin, its overrides type-checked by our
    ``TaskConfig`` (no "loaded without type checks" warning)."""
    import benchmarl.run  # noqa: F401  (a BenchMARL app: the plugin acts only there)
    from benchmarl.hydra_config import load_task_config_from_hydra
    from hydra import compose, initialize_config_module
    from hydra.errors import ConfigCompositionException
    from omegaconf.errors import ValidationError

    def task_of(*overrides: str):
        with initialize_config_module("benchmarl.conf", version_base=None):
            cfg = compose("config", overrides=["task=stagrl/swarm", "algorithm=qmix", *overrides])
        return load_task_config_from_hydra(cfg.task, "stagrl/swarm")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        task = task_of("task.num_agents=4", "task.max_obs_tasks=8")
    assert not [w for w in caught if "type checks" in str(w.message)]
    assert isinstance(task, bm.StagrlClass)
    assert task.config == {**bm.TaskConfig().__dict__, "num_agents": 4, "max_obs_tasks": 8}
    with pytest.raises((ConfigCompositionException, ValidationError)):
        task_of("task.num_agents=many")  # the schema's int | None
    with pytest.raises(ConfigCompositionException):
        task_of("task.nosuch=1")  # unknown key
    with pytest.raises(ValueError, match="max_obs_tasks must be a positive integer"):
        task_of("task.max_obs_tasks=0")

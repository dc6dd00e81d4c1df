"""The trainer's loggers: one interface (stagrl.experiments.run_log.Logger), hyper-parameters
at the start and the end, scalars by env steps; W&B and MLflow exercised through stand-in
modules with their call signatures (neither is a dependency)."""

from __future__ import annotations

import importlib.machinery
import sys
import types
from pathlib import Path

import pytest

from stagrl.config import ScenarioConfig
from stagrl.experiments import run_log
from stagrl.experiments.run_config import RunConfig
from stagrl.experiments.train import train

TINY = ScenarioConfig(num_agents=3, horizon=12)


def _module(name: str) -> types.ModuleType:
    mod = types.ModuleType(name)
    mod.__spec__ = importlib.machinery.ModuleSpec(name, None)
    return mod


@pytest.fixture
def stand_ins(monkeypatch: pytest.MonkeyPatch) -> list[tuple]:
    calls: list[tuple] = []

    class Run:
        def __init__(self) -> None:
            self.config = types.SimpleNamespace(
                update=lambda d, allow_val_change: calls.append(("wandb.config", dict(d)))
            )
            self.summary: dict = {}

        def log(self, row: dict) -> None:
            calls.append(("wandb.log", dict(row)))

        def finish(self) -> None:
            calls.append(("wandb.finish", dict(self.summary)))

    wandb = _module("wandb")
    wandb.init = lambda **kw: calls.append(("wandb.init", kw)) or Run()
    mlflow = _module("mlflow")
    mlflow.set_tracking_uri = lambda uri: calls.append(("mlflow.uri", uri))
    mlflow.start_run = lambda run_name: calls.append(("mlflow.start", run_name))
    mlflow.log_params = lambda d: calls.append(("mlflow.params", dict(d)))
    mlflow.log_metrics = lambda d, step: calls.append(("mlflow.metrics", dict(d), step))
    mlflow.end_run = lambda: calls.append(("mlflow.end",))
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    monkeypatch.setitem(sys.modules, "mlflow", mlflow)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return calls


def test_every_logger_gets_hparams_at_the_start_and_scalars_by_env_steps(
    tmp_path: Path, stand_ins: list[tuple]
) -> None:
    out = tmp_path / "run"
    result = train("stagrl", TINY, out_dir=out, iterations=2, progress=False, eval_every=0,
                   loggers=("tensorboard", "wandb", "mlflow"))  # fmt: skip
    kinds = [c[0] for c in stand_ins]
    # hyper-parameters before the first scalar, for both
    assert kinds.index("wandb.config") < kinds.index("wandb.log")
    assert kinds.index("mlflow.params") < kinds.index("mlflow.metrics")
    params = next(c[1] for c in stand_ins if c[0] == "mlflow.params")
    assert params["seed"] == 0 and params["scenario/num_agents"] == 3 and params["algo"]
    steps = [c[2] for c in stand_ins if c[0] == "mlflow.metrics"]
    assert len(steps) == 2 and steps[-1] == result["env_steps"] and steps[0] < steps[1]
    logged = [c[1] for c in stand_ins if c[0] == "wandb.log"]
    assert [r["env_steps"] for r in logged] == steps and "episode_return" in logged[0]
    assert set(kinds[-2:]) == {"wandb.finish", "mlflow.end"}  # closed at the end
    init = next(c[1] for c in stand_ins if c[0] == "wandb.init")
    assert init["mode"] == "offline" and init["dir"] == str(out)  # nothing leaves the machine
    tb = list((out / "tb").glob("events.out.tfevents.*"))
    assert tb and any(b"hparams" in f.read_bytes() for f in tb)  # text at start, HPARAMS at end
    assert (out / "progress.csv").read_text().count("\n") == 3  # header + 2 iterations


def test_logger_names_and_packages_are_checked() -> None:
    with pytest.raises(ValueError, match="unknown logger 'neptune'; known: tensorboard, wandb"):
        RunConfig(loggers=("neptune",))
    assert RunConfig(loggers=["wandb"]).loggers == ("wandb",)  # a TOML list
    if "wandb" not in sys.modules:
        with pytest.raises(ValueError, match="pip install wandb"):
            run_log.check_loggers(["wandb"])


def test_the_cli_refuses_an_unknown_or_missing_logger_in_one_line(tmp_path: Path, capsys) -> None:
    from stagrl import cli

    for names, message in (("neptune", "unknown logger 'neptune'"), ("mlflow,wandb", "pip")):
        if names != "neptune" and {"mlflow", "wandb"} & set(sys.modules):
            continue
        out = tmp_path / "run"
        rc = cli.main(["train", "stagrl", "--loggers", names, "--out", str(out), "--iterations",
                       "1", "--agents", "3", "--set", "horizon=10"])  # fmt: skip
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and message in err, err
        assert not out.exists()

"""Recipes as files (configs/*.toml): each shipped file is its recipe, and ``stagrl train
--config FILE`` builds the same run as ``--recipe NAME``; overrides and bad files."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from stagrl import cli
from stagrl.experiments import train as train_mod
from stagrl.experiments.config_files import load_config, override
from stagrl.experiments.train import RECIPES

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# the recipes that train a shipped checkpoint (checkpoints/zoo.toml names their files)
SHIPPED = ("paper", "ours", "ours-relay-fcfs", "ours-relay-finish", "ours-relay-complete")


# recipe files of other algorithms (no --recipe name): file stem -> algo
OTHERS = {"auction-dagger": "stagrl-auction"}


def test_the_shipped_recipes_are_files() -> None:
    assert sorted(p.stem for p in CONFIGS.glob("*.toml")) == sorted((*SHIPPED, *OTHERS))
    for name, algo in OTHERS.items():
        assert load_config(CONFIGS / f"{name}.toml")[0] == algo, name
    for name in SHIPPED:
        assert load_config(CONFIGS / f"{name}.toml") == ("stagrl", RECIPES[name]), name


def _captured_run(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, *argv: str) -> dict:
    """The arguments ``stagrl train`` passes to the trainer (which is not run)."""
    seen: dict[str, Any] = {}

    def fake_train(*args: Any, **kwargs: Any) -> dict:
        seen.update(enumerate(args), **kwargs)
        raise SystemExit(0)

    monkeypatch.setattr(train_mod, "train", fake_train)
    out = tmp_path / f"run{len(list(tmp_path.iterdir()))}"
    rc = cli.main(["train", "stagrl", *argv, "--iterations", "1", "--out", str(out)])
    assert rc == 0 and seen
    seen.pop(5)  # the run folder
    return seen


@pytest.mark.parametrize("name", SHIPPED)
def test_config_builds_the_run_of_its_recipe(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, name: str
) -> None:
    by_file = _captured_run(monkeypatch, tmp_path, "--config", str(CONFIGS / f"{name}.toml"))
    by_name = _captured_run(monkeypatch, tmp_path, "--recipe", name)
    assert by_file == by_name
    scenario, ppo, actor, critic = (by_file[i] for i in range(1, 5))
    for built, changes in zip(
        (scenario, ppo, actor, critic), (RECIPES[name].scenario, RECIPES[name].ppo,
                                         RECIPES[name].actor, RECIPES[name].critic), strict=True
    ):  # fmt: skip
        assert {k: built.to_dict()[k] for k in changes} == changes


def test_dotted_set_overrides_one_field(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    path = str(CONFIGS / "ours-relay-complete.toml")
    run = _captured_run(
        monkeypatch, tmp_path, "--config", path, "--set", "ppo.lr=0.001",
        "--set", "actor.commit=false", "--set", "horizon=50", "--set", "scenario.w_exp=2",
    )  # fmt: skip
    assert run[2].lr == 0.001 and run[2].bc_teacher == "least-cost-reach"
    assert run[3].commit is False and run[3].prior_reach == 600.0
    assert run[1].horizon == 50 and run[1].w_exp == 2.0 and run[1].reward == "coop-done"
    with pytest.raises(ValueError, match="no field 'nope'"):
        override(RECIPES["paper"], {"critic.nope": 1})


@pytest.mark.parametrize(
    ("content", "extra", "needle"),
    [
        ('algo = "stagrl"\ncolour = 1\n', [], "unknown key 'colour'"),
        ("[actor]\nwings = 2\n", [], "[actor] has no field 'wings'"),
        ("[ppo]\nnum_envs = 0\n", [], "[ppo]: invalid PPOConfig"),
        ('algo = "mappo"\n', [], "algo must be one of stagrl"),
        ("[scenario\n", [], "not valid TOML"),
        ("", ["--set", "ppo.nope=1"], "[ppo] has no field 'nope'"),
        ("", ["--set", "optim.lr=1"], "SECTION.KEY with SECTION one of"),
        ("", ["--recipe", "ours"], "--recipe and --config"),
    ],
)
def test_bad_config_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str, extra: list, needle: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(content, "utf-8")
    argv = ["train", "stagrl", "--config", str(path), *extra, "--out", str(tmp_path / "r")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "r").exists()


def test_config_errors_without_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "r")
    for argv, needle in (
        (["--config", str(tmp_path / "none.toml")], "no such file"),
        (["--set", "ppo.lr=1"], "needs --config or --recipe"),
        (["--recipe", "ours", "--set", "ppo.lr=-1"], "invalid PPOConfig"),
    ):
        assert cli.main(["train", "stagrl", *argv, "--out", out]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and needle in err, err

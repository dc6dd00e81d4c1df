"""The model zoo (checkpoints/zoo.toml) against the checkpoints in the tree: every entry's
file exists with its sha256 and its own metadata; every .pt in checkpoints/ is an entry;
``stagrl zoo`` lists it and ``--check`` catches a changed or unlisted file."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
import torch

from stagrl import cli
from stagrl.config import ScenarioConfig
from stagrl.policies import POLICIES, make_policy
from stagrl.policies.learned import LearnedPolicy, MAPPOPolicy, zoo_defaults
from stagrl.zoo import check_zoo, load_zoo

ROOT = Path(__file__).resolve().parents[1]
CKPT_DIR = ROOT / "checkpoints"
ZOO = CKPT_DIR / "zoo.toml"


def test_every_entry_has_its_file_and_every_checkpoint_an_entry() -> None:
    entries = load_zoo(ZOO)
    for e in entries:
        assert e.path.is_file(), e.file
        assert hashlib.sha256(e.path.read_bytes()).hexdigest() == e.sha256, e.file
    assert {e.file for e in entries} == {p.name for p in CKPT_DIR.glob("*.pt")}
    assert check_zoo(entries, CKPT_DIR) == []


def test_entries_agree_with_the_checkpoints_and_the_registry() -> None:
    for e in load_zoo(ZOO):
        data = torch.load(e.path, map_location="cpu", weights_only=True)
        got = {k: data.get(k) for k in ("algo", "seed", "iteration", "env_steps")}
        want = {"algo": e.algo, "seed": e.seed, "iteration": e.iterations}
        assert {**want, "env_steps": e.env_steps} == got, e.name
        assert e.policy in POLICIES and POLICIES[e.policy].learned, e.name
        assert POLICIES[e.policy].algo == e.algo, e.name
        if e.config is not None:
            assert (ROOT / e.config).is_file(), e.config


def test_every_learned_default_is_a_zoo_model_of_its_allocator() -> None:
    entries = load_zoo(ZOO)
    for name, cls in POLICIES.items():
        if cls.learned:  # a file may back several allocators: one entry of it is this one's
            file = Path(cls.default_checkpoint).name
            assert any(e.file == file and e.policy == name for e in entries), name


def test_the_registry_takes_each_learned_default_from_the_zoo(tmp_path: Path) -> None:
    defaults = zoo_defaults(ZOO)  # the model named after each allocator
    assert defaults["stagrl"] == "checkpoints/stagrl-n30-l0.6.pt"
    assert set(defaults) <= set(POLICIES), sorted(set(defaults) - set(POLICIES))
    learned = {n: c.default_checkpoint for n, c in POLICIES.items() if issubclass(c, LearnedPolicy)}
    assert learned == {name: defaults.get(name) for name in learned}
    assert zoo_defaults(tmp_path / "no-zoo.toml") == {}


def test_a_learned_allocator_without_a_zoo_model_is_a_one_line_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(MAPPOPolicy, "default_checkpoint", None)
    assert not MAPPOPolicy.available()
    with pytest.raises(ValueError, match="mappo has no default checkpoint") as err:
        make_policy("mappo", ScenarioConfig())
    assert "\n" not in str(err.value)


def _copy_zoo(tmp_path: Path, names: tuple[str, ...]) -> Path:
    """A zoo of the entries ``names`` (their files copied) in ``tmp_path``."""
    text = ZOO.read_text("utf-8")
    blocks = text.split("\n[[model]]\n")
    keep = [b for b in blocks[1:] if any(f'name = "{n}"\n' in b for n in names)]
    assert len(keep) == len(names)
    out = tmp_path / "zoo.toml"
    out.write_text("".join("\n[[model]]\n" + b for b in keep), "utf-8")
    for e in load_zoo(out):
        shutil.copy(CKPT_DIR / e.file, e.path)
    return out


def test_cli_lists_and_checks(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    zoo = _copy_zoo(tmp_path, ("mappo", "stagrl-paper"))
    assert cli.main(["zoo", "--zoo", str(zoo), "--check"]) == 0
    out = capsys.readouterr().out
    assert "mappo-n30-l0.6.pt" in out and "all 2 files match" in out
    assert cli.main(["zoo", "--zoo", str(zoo), "--name", "mappo"]) == 0
    assert "test_tcr" in capsys.readouterr().out

    (tmp_path / "stray.pt").write_bytes(b"x")  # a checkpoint the zoo does not list
    with (tmp_path / "mappo-n30-l0.6.pt").open("ab") as f:  # a changed file
        f.write(b"\0")
    assert cli.main(["zoo", "--zoo", str(zoo), "--check"]) == 1
    out = capsys.readouterr().out
    assert "FAIL mappo: " in out and "stray.pt: not in the zoo" in out
    assert "stagrl-paper" not in "".join(x for x in out.splitlines() if x.startswith("FAIL"))


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda t: t.replace('algo = "mappo"', 'algo = "mappo"\ncolour = "red"'), "'colour'"),
        (lambda t: t.replace("seed = 0\n", ""), "missing key 'seed'"),
        (lambda t: t.replace("seed = 0", 'seed = "0"'), "seed must be int"),
        (lambda t: t.replace('file = "mappo', 'file = "../mappo'), "file must be a name"),
        (lambda t: t + t, "appears twice"),
        (lambda t: t + "\n[[", "not valid TOML"),
    ],
)
def test_bad_zoo_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], edit, needle: str
) -> None:
    zoo = _copy_zoo(tmp_path, ("mappo",))
    zoo.write_text(edit(zoo.read_text("utf-8")), "utf-8")
    assert cli.main(["zoo", "--zoo", str(zoo)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err, err

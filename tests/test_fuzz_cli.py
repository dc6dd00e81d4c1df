"""The error contract under a table of bad inputs, run in-process through ``stagrl.cli.main``:
every subcommand, every ScenarioConfig field, crafted checkpoints (malicious pickles
included) and the output-path cases each give exactly one ``stagrl: error:`` line on
stderr, exit status 2, no traceback, and leave no file or folder behind. Every case fails
in validation, before any work, so the whole table runs in seconds."""

from __future__ import annotations

import json
import os
import pickle
from dataclasses import fields
from pathlib import Path

import pytest
import torch

from stagrl import cli
from stagrl.algorithms import get_algorithm
from stagrl.config import ScenarioConfig
from stagrl.env.observation import obs_layout
from stagrl.experiments.run_loop import CHECKPOINT
from stagrl.outputs import lock_dir, lock_file
from stagrl.policies.learned import CHECKPOINT_FORMAT, CHECKPOINT_VERSION
from stagrl.presets import scenario

CANARY = "PWNED"  # a malicious pickle that ran would create this file


class _Evil:
    """Unpickling this opens (creates) the canary: what a foreign pickle could do."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


# ---------------------------------------------------------------------- every config field
FLOAT_BAD = ["abc", "none", "inf", "-inf", "nan", "true", "1e308", "[1]"]
POSITIVE_BAD = ["0", "-1", "1e-300"]
FIELD_BAD: dict[str, list[str]] = {
    "num_agents": ["0", "-3", "1.5", "abc", "none", "true", str(2**60)],
    "horizon": ["0", "-1", "2.5", "abc", "none", "false", str(2**60)],
    "relay_hops": ["-1", "1.5", "abc", "none", "true", str(2**60)],
    "max_obs_tasks": ["0", "-1", "1.5", "abc", "true"],
    "service_intent": ["1", "abc", "none"],
    "relay_claims": ["1", "abc", "none"],
    "ground_when_empty": ["1", "abc", "none"],
    "rate_profile": ["nope", "1", "true", "none"],
    "reward": ["nope", "1", "true", "none"],
    "speed_classes": ["abc", "none", "1", "true", "[1]"],
    "num_task_types": ["-1", "1.5", "abc", "none", "true", str(2**60)],
    "radio_loss": ["-0.1", "1", "abc", "nan", "inf", "true"],
    "radio_latency": ["-1", "1.5", "abc", "true", "300", str(2**60)],
}
for _f in fields(ScenarioConfig):
    if _f.name not in FIELD_BAD:  # the float fields
        FIELD_BAD[_f.name] = list(FLOAT_BAD)
for _name in ("world_size", "dt", "v_max", "a_max", "obs_radius", "comm_radius"):
    FIELD_BAD[_name] += POSITIVE_BAD
FIELD_BAD["energy_capacity"] += POSITIVE_BAD
for _name in ("arrival_rate", "arrival_radius", "energy_per_metre"):
    FIELD_BAD[_name].append("-1")
FIELD_BAD["dt"].append("0.0001")
FIELD_BAD["deadline_min"] += ["0", "500"]  # above deadline_max: an empty range
FIELD_BAD["service_min"] += ["0", "500"]

SET_CASES = [
    (["evaluate", "--policy", "greedy", "--set", f"{name}={value}"], name)
    for name, values in FIELD_BAD.items()
    for value in values
] + [
    (["evaluate", "--set", "nosuch=1"], "unknown field(s) ['nosuch']"),
    (["evaluate", "--set", "=1"], "--set expects key=value"),
    (["evaluate", "--rate", "1e308"], "--rate 1e+308"),
    (["evaluate", "--rate", "nan"], "--rate"),
    (["evaluate", "--agents", str(2**60)], "--agents"),
    (["evaluate", "--rate", "0.5", "--set", "arrival_rate=0.6"], "conflicts"),
]

# ---------------------------------------------------------------------- every subcommand
T = ["train", "stagrl", "--out", "{tmp}/run", "--iterations", "1"]
EV = ["evaluate", "--policy", "greedy", "--episodes", "1"]
RD = ["render", "--policy", "greedy"]
PLOT = ["plot", "training", "{tmp}/logs/good"]
SEEDS = ["plot", "seeds", "--group", "a={tmp}/logs/good"]
FLAG_CASES = [
    # the global flags
    (["--threads", "0", "evaluate"], "--threads"),
    (["--threads", "100000", "evaluate"], "--threads"),
    (["--threads", "100000000000000000000", "evaluate"], "--threads"),
    (["--threads", "1e20", "evaluate"], "--threads"),
    (["--threads", "-1", "evaluate"], "--threads"),
    (["frobnicate"], "invalid choice"),
    ([], "required"),
    (["--bogus"], "required"),
    # evaluate
    (["evaluate", "--episodes", "0"], "--episodes must be > 0"),
    (["evaluate", "--episodes", "-5"], "--episodes must be > 0"),
    (["evaluate", "--episodes", "1e3"], "--episodes: invalid int value"),
    (["evaluate", "--episodes", str(2**60)], "--episodes"),
    (["evaluate", "--num-envs", "0"], "--num-envs must be > 0"),
    (["evaluate", "--seed", "-1"], "--seed"),
    (["evaluate", "--seed", "1e23"], "--seed"),
    (["evaluate", "--seed", "100000000000000000000000"], "--seed"),
    (["evaluate", "--offline-episodes", "0"], "--offline-episodes must be > 0"),
    (["evaluate", "--policy", "nope"], "unknown policy 'nope'"),
    (["evaluate", "--policy", "greedy", "--policy-opt", "greedy.foo=1"], "no option 'foo'"),
    (["evaluate", "--policy", "greedy", "--policy-opt", "nodot"], "NAME.KEY=VALUE"),
    (["evaluate", "--policy", "greedy", "--policy-opt", "cbba.rounds=2"], "not being"),
    (["evaluate", "--policy", "greedy", "--checkpoint", "x.pt"], "--checkpoint/--sample"),
    (["evaluate", "--policy", "greedy", "--sample"], "--checkpoint/--sample"),
    (["evaluate", "--policy", "greedy", "--agents", "100000"], "--agents"),
    (["evaluate", "--policy", "greedy", "--episodes", "1000000000"], "--episodes"),
    # render
    ([*RD, "--out", "{tmp}/x.gif", "--fps", "0"], "--fps"),
    ([*RD, "--out", "{tmp}/x.gif", "--steps", "0"], "--steps"),
    ([*RD, "--out", "{tmp}/x.gif", "--seed", "-1"], "--seed"),
    (["render", "--policy", "nope", "--out", "{tmp}/x.gif"], "unknown policy 'nope'"),
    (["render", "--policy", "greedy"], "--out"),
    ([*RD, "--out", "{tmp}/x.gif", "--set", "dt=0"], "dt"),
    # plot
    (["plot", "training", "{tmp}/nothere", "--out", "{tmp}/p.png"], "no training log"),
    ([*PLOT, "--out", "{tmp}/p.png", "--reference", "h=abc"], "--reference h=abc"),
    ([*PLOT, "--out", "{tmp}/p.png", "--reference", "noequals"], "--reference expects"),
    ([*PLOT, "--out", "{tmp}/p.png", "--x", "nope"], "invalid choice"),
    ([*PLOT, "--out", "{tmp}/p.png", "--label", "a", "--label", "b"], "expected 1 labels"),
    (["plot", "seeds", "--group", "nolabel", "--out", "{tmp}/p.png"], "--group expects"),
    (["plot", "seeds", "--group", "a=", "--out", "{tmp}/p.png"], "--group expects"),
    ([*SEEDS, "--out", "{tmp}/p.png", "--metric", "nope"], "invalid choice"),
    (["plot", "seeds", "--group", "a={tmp}/nothere", "--out", "{tmp}/p.png"], "no training log"),
    (["plot", "nope"], "invalid choice"),
    # bench
    (["bench", "env", "--num-envs", "0"], "--num-envs"),
    (["bench", "env", "--num-envs", "100000000"], "lower --num-envs"),
    (["bench", "env", "--rate", "1e308"], "arrival_rate"),
    (["bench", "env", "--rate", "inf"], "--rate"),
    (["bench", "env", "--agents", "0"], "--agents"),
    (["bench", "policy", "--policy", "nope"], "unknown policy 'nope'"),
    (["bench", "policy", "--policy", "greedy", "--checkpoint", "x.pt"], "--checkpoint applies"),
    (["bench", "policy", "--repeats", "0"], "--repeats"),
    (["bench", "policy", "--agents", "0"], "--agents"),
    (["bench", "policy", "--agents", "100000"], "lower --agents"),
    (["bench", "train", "nope"], "unknown algorithm 'nope'"),
    (["bench", "train", "stagrl", "--iterations", "0"], "--iterations must be > 0"),
    (["bench", "train", "stagrl", "--num-envs", "0"], "--num-envs must be > 0"),
    (["bench", "env", "--steps", "0"], "--steps must be > 0"),
    (["bench"], "required"),
    # train
    ([*T, "--seed", "-1"], "--seed"),
    ([*T, "--seed", "100000000000000000000000"], "--seed"),
    ([*T, "--eval-seed", "-1"], "--eval-seed"),
    ([*T, "--minutes", "1"], "not allowed with argument"),
    (["train", "stagrl", "--out", "{tmp}/run", "--minutes", "-1"], "--minutes must be > 0"),
    (["train", "stagrl", "--out", "{tmp}/run", "--minutes", "inf"], "--minutes"),
    (["train", "stagrl", "--out", "{tmp}/run", "--iterations", "0"], "--iterations must be"),
    ([*T, "--checkpoint-minutes", "0"], "--checkpoint-minutes must be > 0"),
    ([*T, "--eval-every", "-1"], "--eval-every must be >= 0"),
    ([*T, "--eval-episodes", "0"], "--eval-episodes must be > 0"),
    ([*T, "--num-envs", "0"], "num_envs"),
    ([*T, "--rate", "1e308"], "--rate"),
    ([*T, "--rate-range", "0", "1e308"], "rate_range"),
    ([*T, "--rate-range", "1", "nan"], "--rate-range"),
    ([*T, "--eval-cell", "3", "1e308"], "arrival_rate"),
    ([*T, "--agents-range", "5", "2"], "agents_range"),
    ([*T, "--actor", "hidden=1000000000"], "lower --actor/--critic"),
    ([*T, "--actor", "hidden=100000"], "lower --actor/--critic"),
    ([*T, "--actor", "hidden=0"], "hidden"),
    ([*T, "--actor", "nope=1"], "unknown field(s) ['nope']"),
    ([*T, "--critic", "nope=1"], "unknown field(s) ['nope']"),
    ([*T, "--ppo", "lr=abc"], "lr"),
    ([*T, "--ppo", "num_envs=100000"], "lower --num-envs"),
    ([*T, "--maddpg", "tau=0.1"], "--maddpg does not apply"),
    ([*T, "--ablation", "nope"], "nope"),
    ([*T, "--recipe", "nope"], "unknown recipe 'nope'"),
    ([*T, "--allow-empty-replay"], "--allow-empty-replay applies to maddpg"),
    ([*T, "--resume"], "checkpoint.pt not found"),
    (["train", "nope", "--out", "{tmp}/run", "--iterations", "1"], "nope"),
    (["train", "stagrl", "--iterations", "1"], "--out"),
    ([*T, "--set", "comm_radius=abc"], "comm_radius"),
    ([*T, "--set", "dt=1e-300"], "dt"),
    # sweep
    (["sweep", "train", "--seeds", "0", "--out", "{tmp}/sw"], "give the `stagrl train`"),
    (["sweep", "train", "--seeds", "0", "--out", "{tmp}/sw", "--", "stagrl", "--seed", "1"],
     "sets --seed itself"),
    (["sweep", "train", "--seeds", "-1", "--out", "{tmp}/sw", "--", "stagrl"], "--seeds"),
    (["sweep", "train", "--seeds", "0", "--workers", "0", "--out", "{tmp}/sw", "--", "stagrl"],
     "--workers"),
    (["sweep", "train", "--seeds", "0", "--out", "{tmp}/sw", "--", "stagrl", "--bogus"],
     "unrecognized arguments"),
    (["sweep", "train", "--out", "{tmp}/sw", "--", "stagrl"], "--seeds"),
    (["sweep", "nope"], "invalid choice"),
    # reproduce
    (["reproduce", "nope"], "invalid choice"),
    (["reproduce", "table2", "--episodes", "0"], "--episodes must be > 0"),
    (["reproduce", "table2", "--shard-size", "0"], "--shard-size must be > 0"),
    (["reproduce", "table2", "--workers", "0"], "--workers must be > 0"),
    (["reproduce", "table2", "--policy", "nope"], "unknown policy 'nope'"),
    (["reproduce", "table2", "--seed", "-1"], "--seed"),
    (["reproduce", "table2", "--offline-episodes", "0"], "--offline-episodes must be > 0"),
]  # fmt: skip

# ---------------------------------------------------------------------- crafted checkpoints
EVC = ["evaluate", "--policy", "stagrl", "--episodes", "1", "--checkpoint"]
CKPT_CASES = [
    ([*EVC, "{tmp}/ck/missing.pt"], "not found"),
    ([*EVC, "{tmp}/ck"], "not found"),
    ([*EVC, "{tmp}/ck/empty.pt"], "corrupt or not a torch file"),
    ([*EVC, "{tmp}/ck/garbage.pt"], "corrupt or not a torch file"),
    ([*EVC, "{tmp}/ck/raw_pickle.pt"], "corrupt or not a torch file"),
    ([*EVC, "{tmp}/ck/zip_payload.pt"], "corrupt or not a torch file"),
    ([*EVC, "{tmp}/ck/valid_plus_payload.pt"], "corrupt or not a torch file"),
    ([*EVC, "{tmp}/ck/a_list.pt"], "is not a stagrl-checkpoint file"),
    ([*EVC, "{tmp}/ck/other_format.pt"], "is not a stagrl-checkpoint file"),
    ([*EVC, "{tmp}/ck/version_9.pt"], "format version 9"),
    ([*EVC, "{tmp}/ck/actor_config_list.pt"], "'actor_config' must be a dict"),
    ([*EVC, "{tmp}/ck/no_claims_list.pt"], "'actor_config' must be a dict"),
    ([*EVC, "{tmp}/ck/obs_layout_list.pt"], "'obs_layout' must be a dict"),
    ([*EVC, "{tmp}/ck/no_algo.pt"], "lacks the field 'algo'"),
    ([*EVC, "{tmp}/ck/algo_int.pt"], "'algo' must be a str"),
    ([*EVC, "{tmp}/ck/algo_mappo.pt"], "for algorithm 'mappo'"),
    ([*EVC, "{tmp}/ck/no_scenario.pt"], "lacks the field 'scenario'"),
    ([*EVC, "{tmp}/ck/no_actor.pt"], "lacks the field 'actor'"),
    ([*EVC, "{tmp}/ck/bad_scenario.pt"], "comm_radius"),
    ([*EVC, "{tmp}/ck/bad_state.pt"], "does not match its actor"),
    ([*EVC, "{tmp}/ck/huge_actor.pt"], "needs about"),
    ([*EVC, "{tmp}/ck/other_layout.pt"], "observation layout"),
    (["render", "--policy", "stagrl", "--out", "{tmp}/x.gif", "--checkpoint",
      "{tmp}/ck/actor_config_list.pt"], "'actor_config' must be a dict"),
    (["bench", "policy", "--checkpoint", "{tmp}/ck/raw_pickle.pt"], "corrupt"),
    (["train", "stagrl", "--out", "{tmp}/runs/no_seed", "--resume", "--iterations", "2"],
     "lacks the field 'seed'"),
    (["train", "stagrl", "--out", "{tmp}/runs/no_scenario", "--resume", "--iterations", "2"],
     "lacks the field 'scenario'"),
    (["train", "stagrl", "--out", "{tmp}/runs/seed_str", "--resume", "--iterations", "2"],
     "'seed' must be a int"),
    (["train", "stagrl", "--out", "{tmp}/runs/no_ppo", "--resume", "--iterations", "2"],
     "lacks the field 'ppo'"),
    (["train", "stagrl", "--out", "{tmp}/runs/payload", "--resume", "--iterations", "2"],
     "corrupt or not a torch file"),
]  # fmt: skip

# ---------------------------------------------------------------------- output paths
BAD_FILES = [  # (path, text the line must hold)
    ("", "is empty"),
    ("{tmp}/newdir/", "ends with '/'"),
    ("{tmp}/adir", "is a folder"),
    ("{tmp}/afile/x.out", "is a file, not a folder"),
    ("/dev/null", "not a regular file"),
    ("{tmp}/fifo", "not a regular file"),
    ("{tmp}/link_dev", "not to a regular file"),
    ("{tmp}/link_dir", "not to a regular file"),
    ("{tmp}/dangling", "does not exist"),
    ("/proc/x.out", "cannot write in /proc"),
]
BAD_DIRS = [
    ("", "is empty"),
    ("{tmp}/afile", "is a file, not a folder"),
    ("{tmp}/afile/sub", "is a file, not a folder"),
    ("/dev/null", "is a file, not a folder"),
    ("/proc/x", "cannot write in /proc"),
]
FILE_FLAGS = [  # a command whose output file is its last argument
    (["evaluate", "--policy", "greedy", "--episodes", "1", "--json"], "--json"),
    (["render", "--policy", "greedy", "--out"], "--out"),
    (["plot", "training", "{tmp}/logs/good", "--out"], "--out"),
    (["plot", "seeds", "--group", "a={tmp}/logs/good", "--out"], "--out"),
]
DIR_FLAGS = [
    (["train", "stagrl", "--iterations", "1", "--out"], "--out"),
    (["reproduce", "table4", "--quick", "--out"], "--out"),
    (["benchmarl", "--out"], "--out"),
    (["sweep", "train", "--seeds", "0", "--out", "{path}", "--", "stagrl"], "--out"),
]
PATH_CASES = [
    ([*argv, path], f"{flag}") if "{path}" not in argv else
    ([a.replace("{path}", path) for a in argv], f"{flag}")
    for argv, flag in FILE_FLAGS for path, _ in BAD_FILES
] + [
    ([a.replace("{path}", path) for a in argv] if "{path}" in argv else [*argv, path], flag)
    for argv, flag in DIR_FLAGS for path, _ in BAD_DIRS
]  # fmt: skip
PATH_NEEDLES = [n for _ in FILE_FLAGS for _, n in BAD_FILES] + [
    n for _ in DIR_FLAGS for _, n in BAD_DIRS
]
PATH_CASES = [(argv, needle) for (argv, _), needle in zip(PATH_CASES, PATH_NEEDLES, strict=True)]

# logs for plot: a good one (to reach the path checks) and malformed ones
LOGS = {
    "good": "iteration,env_steps,wall_s,tcr,eval/tcr\n1,300,1.0,50.0,\n2,600,2.0,55.0,60.0\n",
    "empty": "",
    "header_only": "iteration,env_steps,wall_s,tcr,eval/tcr\n",
    "short_row": "iteration,env_steps,wall_s,tcr,eval/tcr\n1,300\n",
    "long_row": "iteration,env_steps,wall_s,tcr,eval/tcr\n1,300,1,2,3,4,5,6\n",
    "no_env_steps": "iteration,wall_s,tcr\n1,1.0,50\n",
    "no_tcr": "iteration,env_steps,wall_s\n1,300,1.0\n",
    "binary": "\udcff\udcfe\x00\x01",
}
MALFORMED = [name for name in LOGS if name not in ("good", "short_row", "long_row")]
LOG_CASES = [
    (["plot", "training", f"{{tmp}}/logs/{name}", "--out", "{tmp}/p.png"], "training log")
    for name in MALFORMED
] + [
    (["plot", "seeds", "--group", f"a={{tmp}}/logs/{name}", "--out", "{tmp}/p.png"],
     "progress.csv")
    for name in MALFORMED
] + [
    (["plot", "seeds", "--group", "a={tmp}/logs/short_row", "--out", "{tmp}/p.png",
      "--metric", "completion_rate"], "no column 'eval/completion_rate'"),
]  # fmt: skip

CASES = SET_CASES + FLAG_CASES + CKPT_CASES + PATH_CASES + LOG_CASES


def _checkpoint() -> dict:
    """A well-formed checkpoint dict of a small STA-GRL run (what the crafted ones alter)."""
    from stagrl.algorithms.ppo import PPOConfig

    spec = get_algorithm("stagrl")
    scen = ScenarioConfig()
    actor_cfg, critic_cfg = spec.actor_config(), spec.critic_config()
    return {
        "format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "algo": "stagrl",
        "obs_layout": obs_layout(), "scenario": scen.to_dict(),
        "actor_config": actor_cfg.to_dict(), "critic_config": critic_cfg.to_dict(),
        "ppo": PPOConfig().to_dict(), "actor": spec.make_actor(actor_cfg, scen).state_dict(),
        "critic": spec.make_critic(critic_cfg, scen).state_dict(),
        "seed": 0, "iteration": 1, "env_steps": 300, "wall_s": 1.0,
    }  # fmt: skip


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The files the cases point at; built once (the cases change nothing in it)."""
    tmp = tmp_path_factory.mktemp("fuzz")
    canary = str(tmp / CANARY)
    (tmp / "afile").write_text("x")
    (tmp / "adir").mkdir()
    os.mkfifo(tmp / "fifo")
    (tmp / "link_dev").symlink_to("/dev/null")
    (tmp / "link_dir").symlink_to(tmp / "adir")
    (tmp / "dangling").symlink_to(tmp / "missing")
    (tmp / "logs").mkdir()
    for name, text in LOGS.items():
        (tmp / "logs" / name).mkdir()
        data = text.encode("utf-8", "surrogateescape")
        (tmp / "logs" / name / "progress.csv").write_bytes(data)
    ck = tmp / "ck"
    ck.mkdir()
    good = _checkpoint()
    (ck / "empty.pt").write_bytes(b"")
    (ck / "garbage.pt").write_bytes(os.urandom(256))
    (ck / "raw_pickle.pt").write_bytes(pickle.dumps(_Evil(canary), protocol=2))
    torch.save(_Evil(canary), ck / "zip_payload.pt")
    torch.save({**good, "extra": _Evil(canary)}, ck / "valid_plus_payload.pt")
    torch.save([1, 2], ck / "a_list.pt")
    variants = {
        "other_format": {**good, "format": "other"},
        "version_9": {**good, "format_version": 9},
        "actor_config_list": {**good, "actor_config": [1, 2]},
        "no_claims_list": {
            **good, "actor_config": [1], "obs_layout": {
                k: v for k, v in good["obs_layout"].items() if k != "claims"},
        },
        "obs_layout_list": {**good, "obs_layout": [1]},
        "algo_int": {**good, "algo": 5},
        "algo_mappo": {**good, "algo": "mappo"},
        "bad_scenario": {**good, "scenario": {**good["scenario"], "comm_radius": "abc"}},
        "bad_state": {**good, "actor": {"w": torch.zeros(3)}},
        "huge_actor": {**good, "actor_config": {**good["actor_config"], "hidden": 10**9}},
        "other_layout": {**good, "obs_layout": {**good["obs_layout"], "agent": 999}},
    }  # fmt: skip
    for key in ("algo", "scenario", "actor"):
        variants[f"no_{key}"] = {k: v for k, v in good.items() if k != key}
    for name, data in variants.items():
        torch.save(data, ck / f"{name}.pt")
    runs = {
        "no_seed": {k: v for k, v in good.items() if k != "seed"},
        "no_scenario": {k: v for k, v in good.items() if k != "scenario"},
        "seed_str": {**good, "seed": "0"},
        "no_ppo": {k: v for k, v in good.items() if k != "ppo"},
    }
    for name, data in runs.items():
        (tmp / "runs" / name).mkdir(parents=True)
        torch.save(data, tmp / "runs" / name / CHECKPOINT)
    (tmp / "runs" / "payload").mkdir()
    torch.save({**good, "x": _Evil(canary)}, tmp / "runs" / "payload" / CHECKPOINT)
    return tmp


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            path = os.path.join(dirpath, name)
            st = os.lstat(path)
            out[os.path.relpath(path, root)] = (st.st_mode, st.st_size)
    return out


def test_the_table_is_large_and_names_every_field() -> None:
    assert len(CASES) >= 150
    named = {needle for argv, needle in SET_CASES}
    assert {f.name for f in fields(ScenarioConfig)} <= named
    assert {argv[0] for argv, _ in CASES if argv and not argv[0].startswith("-")} >= {
        "evaluate", "render", "plot", "bench", "train", "sweep", "reproduce",
    }  # fmt: skip


@pytest.mark.parametrize("argv,needle", CASES, ids=[" ".join(a)[:80] for a, _ in CASES])
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(
    world: Path, argv: list[str], needle: str, capsys, monkeypatch
) -> None:
    monkeypatch.chdir(world)
    monkeypatch.setenv("STAGRL_MAX_MEMORY_GB", "8")  # the same limit on every machine
    before = _tree(world)
    args = [a.replace("{tmp}", str(world)) for a in argv]
    rc = cli.main(args)
    out, err = capsys.readouterr()
    lines = err.strip("\n").split("\n")
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("stagrl: error: "), err
    assert "Traceback" not in err
    assert needle.replace("{tmp}", str(world)) in lines[0], lines[0]
    assert _tree(world) == before  # no file or folder made, none removed
    assert not (world / CANARY).exists()  # no foreign pickle ran


def _toml(value: str) -> str:
    """The TOML literal of a ``--set`` text: numbers, inf/nan, bools and arrays as they
    are, anything else as a string."""
    if value in ("inf", "-inf", "nan", "true", "false") or value.startswith("["):
        return value
    try:
        float(value)
    except ValueError:
        return f'"{value}"'
    return value


@pytest.mark.parametrize("name,values", list(FIELD_BAD.items()))
def test_toml_scenario_field_errors_name_the_field(tmp_path: Path, name: str, values) -> None:
    path = tmp_path / "s.toml"
    for value in values:
        path.write_text(f"{name} = {_toml(value)}\n")
        with pytest.raises(ValueError, match=name) as err:
            scenario(path)
        assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_make_env_on_a_folder_is_one_line(tmp_path: Path) -> None:
    from stagrl import make_env

    (tmp_path / "dir.toml").mkdir()
    with pytest.raises(ValueError, match="is a folder, not a TOML file"):
        make_env(str(tmp_path / "dir.toml"))
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe")
    with pytest.raises(ValueError, match="not valid TOML"):
        make_env(str(tmp_path / "bin.toml"))


def test_a_locked_run_folder_refuses_a_second_writer(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setenv("STAGRL_MAX_MEMORY_GB", "8")
    run = tmp_path / "run"
    run.mkdir()
    lock = lock_dir(run)  # another run writing there now
    try:
        with pytest.raises(ValueError, match=rf"in use by another run \(pid {os.getpid()}\)"):
            lock_dir(run)
        rc = cli.main(["train", "stagrl", "--out", str(run), "--iterations", "1",
                       "--agents", "3", "--set", "horizon=10", "--num-envs", "2"])  # fmt: skip
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1, err
        assert f"is in use by another run (pid {os.getpid()})" in err
        assert sorted(p.name for p in run.iterdir()) == [".stagrl.lock"]  # nothing written
    finally:
        lock.release()
    lock_dir(run).release()  # free again once the holder let go


def test_a_json_being_written_refuses_a_second_writer(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sub" / "r.json"
    argv = ["evaluate", "--policy", "greedy", "--agents", "3", "--episodes", "1",
            "--set", "horizon=10", "--json", str(out)]  # fmt: skip
    lock = lock_file(out)  # another evaluate writing this file now
    try:
        rc = cli.main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1, err
        assert f"--json {out} is in use by another run (pid {os.getpid()})" in err
        assert not out.exists()
    finally:
        lock.release(remove=True)
    assert cli.main(argv) == 0 and json.loads(out.read_text())["policies"]
    assert sorted(p.name for p in out.parent.iterdir()) == ["r.json"]  # no lock left


def test_json_through_a_symlink_replaces_its_target_and_keeps_the_link(
    tmp_path: Path, capsys
) -> None:
    target = tmp_path / "real.json"
    target.write_text("old\n")
    link = tmp_path / "latest.json"
    link.symlink_to(target)
    rc = cli.main(["evaluate", "--policy", "greedy", "--episodes", "1", "--agents", "3",
                   "--set", "horizon=10", "--no-progress", "--json", str(link)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert '"policies"' in target.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest.json", "real.json"]

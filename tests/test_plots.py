"""`stagrl plot training` draws a PNG from a training log; bad input is one line, exit 2."""

from pathlib import Path

import pytest

from stagrl.cli import main
from stagrl.reports.plots import read_progress, smooth

CSV = (
    "iteration,env_steps,wall_s,tcr,eval/tcr\n"
    "1,100,10,50,\n2,200,20,55,40\n3,300,30,60,\n4,400,40,62,52\n"
)


@pytest.mark.parametrize("x", ["wall", "env_steps", "both"])
def test_plot_training_writes_png(tmp_path: Path, capsys: pytest.CaptureFixture[str], x) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "progress.csv").write_text(CSV)
    out = tmp_path / "fig" / "curve.png"
    argv = ["plot", "training", str(run), "--out", str(out), "--reference", "ha=55", "--x", x]
    rc = main(argv)
    assert rc == 0, capsys.readouterr().err
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    log = read_progress(run)
    assert list(log["eval/tcr"][[1, 3]]) == [40.0, 52.0]
    assert list(smooth(log["tcr"], 2)) == [50.0, 52.5, 57.5, 61.0]


@pytest.mark.parametrize(
    "argv",
    [
        ["plot", "training", "/nonexistent/run", "--out", "x.png"],
        ["plot", "training", ".", "--out", "x.png", "--reference", "noequals"],
    ],
)
def test_plot_errors(argv: list[str], capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    argv = [a if a != "." else str(tmp_path) for a in argv]
    if "noequals" in argv:
        (tmp_path / "progress.csv").write_text(CSV)
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1


def test_seed_bands_draws_groups_of_runs(tmp_path) -> None:
    import csv

    from stagrl.reports.plots import seed_bands

    runs = []
    for seed in range(3):
        run = tmp_path / f"s{seed}"
        run.mkdir()
        with (run / "progress.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, ["iteration", "env_steps", "eval/tcr", "bc/agreement"])
            w.writeheader()
            for it in range(1, 7):
                w.writerow({"iteration": it, "env_steps": 100 * it,
                            "eval/tcr": 70 + seed + it if it % 2 == 0 else "",
                            "bc/agreement": 0.9 if it <= 2 else ""})  # fmt: skip
        runs.append(run)
    out = seed_bands({"ours": runs}, tmp_path / "fig" / "seeds.png", {"ref": 72.0})
    assert out.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no column"):
        seed_bands({"ours": runs}, tmp_path / "x.png", metric="eval/nothing")


def test_plot_seeds_metric(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # stagrl plot seeds --metric completion_rate reads eval/completion_rate; a seed band
    # of a measure the logs lack, or a reference that is not a number, is one line, exit 2
    run = tmp_path / "run"
    run.mkdir()
    (run / "progress.csv").write_text(
        "iteration,env_steps,eval/tcr,eval/completion_rate\n1,100,70,45\n2,200,72,46\n"
    )
    out = tmp_path / "seeds.png"
    argv = ["plot", "seeds", "--group", f"ours={run}", "--out", str(out)]
    assert main([*argv, "--metric", "completion_rate", "--reference", "rule=46.8"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    (run / "progress.csv").write_text("iteration,env_steps,eval/tcr\n1,100,70\n")
    for extra in (["--metric", "completion_rate"], ["--reference", "rule=abc"]):
        assert main([*argv, *extra]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1

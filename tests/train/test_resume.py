"""``--resume`` takes every metric row from the checkpoint: ``metrics.csv`` and ``logs/`` are
rewritten from it, whatever they hold (cut, garbage, not numbers, deleted), and it says so in one
line."""

import dataclasses
import json
import shutil

import pytest

from torchrl_salved.config import get_preset
from torchrl_salved.train import loop
from torchrl_salved.train.cli import main
from torchrl_salved.train.logging import read_metrics
from torchrl_salved.train.loop import TIME_KEYS, load_run, train

ITERATIONS = 3
FLAGS = ["--preset", "quick", "--method", "cem", "--iterations", str(ITERATIONS)]
FLAGS += ["--train.progress", "false", "--train.figures", "false"]


def _cfg():
    cfg = get_preset("quick")
    changes = dict(method="cem", iterations=ITERATIONS, progress=False, figures=False)
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes))


def _without_times(rows):
    return json.dumps([{k: v for k, v in row.items() if k not in TIME_KEYS} for row in rows])


def _scalars(run_dir):
    """``logs/scalars/<name>.csv`` text by name, wall times left out (they differ between runs)."""
    folder = run_dir / "logs" / "scalars"
    return {p.stem: p.read_text() for p in sorted(folder.glob("*.csv")) if p.stem not in TIME_KEYS}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run, and the same run stopped during its last iteration (checkpoint 2 of 3)."""
    root = tmp_path_factory.mktemp("resume")
    reference = train(_cfg(), root / "ref", run_name="r").run_dir
    real_episode = loop.run_episode
    calls = []

    def killed_in_the_last_episode(*args, **kwargs):
        calls.append(1)
        if len(calls) == ITERATIONS:
            raise KeyboardInterrupt("killed")
        return real_episode(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(loop, "run_episode", killed_in_the_last_episode)
        with pytest.raises(KeyboardInterrupt):
            train(_cfg(), root / "stopped", run_name="r")
    assert load_run(root / "stopped" / "r").iteration == ITERATIONS - 1
    return {"reference": reference, "stopped": root / "stopped" / "r"}


def _cut(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


DAMAGE = {
    "cut in half": _cut,
    "garbage bytes": lambda path: path.write_bytes(b"\xff\xfe\x00garbage\x81\n" * 20),
    "not numbers": lambda path: path.write_text("iteration,cost\none,lots\n"),
    "deleted": lambda path: path.unlink(),
    "rows of another run": lambda path: path.write_text("iteration,cost\n1,5.0\n4,6.0\n5,7.0\n"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_resume_rewrites_a_damaged_metrics_csv_and_logs_from_the_checkpoint(runs, tmp_path, capsys, damage):
    run_dir = tmp_path / "r"
    shutil.copytree(runs["stopped"], run_dir)
    DAMAGE[damage](run_dir / "metrics.csv")
    (run_dir / "logs" / "scalars" / "cost.csv").write_bytes(b"\xffnot,a,number\n")  # logs/ damaged too
    (run_dir / "logs" / "scalars" / "stray.csv").write_text("9,1.0\n")
    assert main(["--logdir", str(tmp_path), "--run-name", "r", "--resume", *FLAGS]) == 0
    out, err = capsys.readouterr()
    lines = [line for line in out.splitlines() if line.startswith("resumed")]
    assert len(lines) == 1 and "Traceback" not in err, (out, err)
    assert f"resumed after iteration {ITERATIONS - 1} of {ITERATIONS}" in lines[0]
    assert "metrics.csv and logs/ rewritten from checkpoint.pt" in lines[0]
    if damage == "deleted":
        assert "metrics.csv was missing" in lines[0]
    assert f"iterations: {ITERATIONS}" in out
    reference = read_metrics(runs["reference"] / "metrics.csv")
    assert _without_times(read_metrics(run_dir / "metrics.csv")) == _without_times(reference)
    assert _scalars(run_dir) == _scalars(runs["reference"])


@pytest.mark.parametrize("damage", ["cut in half", "deleted", "garbage bytes"])
def test_resume_of_a_finished_run_rewrites_its_files_from_the_checkpoint(runs, tmp_path, capsys, damage):
    run_dir = tmp_path / "r"
    shutil.copytree(runs["reference"], run_dir)
    whole = (run_dir / "metrics.csv").read_text()
    DAMAGE[damage](run_dir / "metrics.csv")
    shutil.rmtree(run_dir / "logs")
    result = train(_cfg(), tmp_path, run_name="r", resume=True)
    assert [row["iteration"] for row in result.metrics] == list(range(1, ITERATIONS + 1))
    assert (run_dir / "metrics.csv").read_text() == whole  # every row, wall times included
    assert _scalars(run_dir) == _scalars(runs["reference"])
    assert "rewritten from checkpoint.pt" in capsys.readouterr().out


def test_a_resume_with_intact_files_says_they_matched(runs, tmp_path, capsys):
    run_dir = tmp_path / "r"
    shutil.copytree(runs["reference"], run_dir)
    before = (run_dir / "metrics.csv").read_text()
    train(_cfg(), tmp_path, run_name="r", resume=True)
    assert "(metrics.csv matched)" in capsys.readouterr().out
    assert (run_dir / "metrics.csv").read_text() == before

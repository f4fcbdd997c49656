"""``salved-train --env module:factory`` end to end, then ``salved-certify`` on that run.

The factory is ``user_tasks:make_slider_task`` (a module beside this file): a stateful gymnasium
env with no ``oracle_env``, so its sampled certificate is on the learned model, and says so.
"""

import json
from pathlib import Path

import pytest

from torchrl_salved.certify.cli import main as certify_main
from torchrl_salved.certify.run import MODEL_NOTE
from torchrl_salved.train.cli import main as train_main

FACTORY = "user_tasks:make_slider_task"
SMALL = ["--samples", "64", "--starts", "2", "--steps", "4", "--grid", "6", "4", "--num-candidates", "8"]


@pytest.fixture(scope="module")
def slider_run(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(Path(__file__).parent))  # the factory's module, by its path
        logdir = tmp_path_factory.mktemp("user-task")
        argv = ["--env", FACTORY, "--preset", "quick", "--iterations", "1", "--env.max_steps", "25"]
        argv += ["--logdir", str(logdir), "--run-name", "slider", "--train.figures", "false"]
        assert train_main(argv) == 0
        yield logdir / "slider"


def test_train_runs_a_factory_given_on_the_command_line(slider_run):
    config = json.loads((slider_run / "config.json").read_text())
    assert config["env"]["task"] == FACTORY and config["env"]["max_steps"] == 25
    rows = (slider_run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 2 and "cost" in rows[0].split(",")  # the header and one iteration
    assert (slider_run / "checkpoint.pt").is_file()


def test_a_task_without_oracle_env_is_certified_on_the_model_and_says_so(slider_run, capsys):
    assert certify_main([str(slider_run), *SMALL]) == 0
    out = capsys.readouterr().out
    assert "on the learned model" in out and "true dynamics" not in out
    report = json.loads((slider_run / "certificate.json").read_text())
    assert report["task"] == FACTORY
    assert report["options"]["dynamics"] == "model" and report["options"]["draws"] == "worst"
    assert MODEL_NOTE in report["notes"] and "not the task" in MODEL_NOTE
    assert "copies of the real env" in " ".join(report["notes"])  # the closed loop ran on the real env
    assert 0 < report["certificate"]["num_samples"] <= 64
    assert report["closed_loop"]["num_starts"] == 2 and report["closed_loop"]["steps"] == 4
    low, high = report["region"]["low"], report["region"]["high"]
    assert all(-5.0 <= lo < hi <= 5.0 for lo, hi in zip(low, high))  # the observation bounds clip the box
    assert "coordinates" not in report["region"]  # the observations themselves
    pytest.importorskip("matplotlib")
    assert report["figure"] == "certificate.png" and (slider_run / "certificate.png").stat().st_size > 0


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--dynamics", "task"], "--dynamics task steps the true dynamics"),
        (["--exact"], "--exact needs the true dynamics as bound functions"),
        (["--tube"], "--tube needs the true dynamics as bound functions"),
        (["--exact-model"], "--exact-model supports the Pointbot tasks only"),
    ],
)
def test_what_the_task_cannot_give_is_refused_before_any_work(slider_run, flags, message, capsys):
    before = (slider_run / "certificate.csv").read_text() if (slider_run / "certificate.csv").exists() else None
    assert certify_main([str(slider_run), *SMALL, *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "'slider'" in err[0]
    after = (slider_run / "certificate.csv").read_text() if (slider_run / "certificate.csv").exists() else None
    assert after == before

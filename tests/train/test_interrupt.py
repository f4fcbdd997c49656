"""Ctrl-C and SIGTERM stop ``salved-train`` with one line (the iteration, the last checkpoint,
``--resume``), exit 130 / 143, no traceback and no leaked-semaphore warning."""

import re
import signal
import subprocess
import sys
import time

import pytest

from torchrl_salved.train import loop
from torchrl_salved.train.cli import main
from torchrl_salved.train.interrupt import Terminated
from torchrl_salved.train.loop import load_run

FLAGS = ["--preset", "quick", "--method", "cem", "--train.progress", "false", "--train.figures", "false"]
LINE = re.compile(
    r"salved-train: interrupted at iteration (\d+); the last checkpoint is iteration (\d+); rerun with --resume"
)


@pytest.mark.parametrize("stop,code", [(KeyboardInterrupt, 130), (Terminated, 143)])
def test_an_interrupt_in_an_iteration_is_one_line_naming_the_last_checkpoint(tmp_path, monkeypatch, capsys, stop, code):
    real_episode = loop.run_episode
    calls = []

    def stopped_in_the_second_episode(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise stop()
        return real_episode(*args, **kwargs)

    monkeypatch.setattr(loop, "run_episode", stopped_in_the_second_episode)
    argv = ["--logdir", str(tmp_path), "--run-name", "r", "--iterations", "3", *FLAGS]
    assert main(argv) == code
    out, err = capsys.readouterr()
    assert err.splitlines() == [
        "salved-train: interrupted at iteration 2; the last checkpoint is iteration 1; rerun with --resume"
    ]
    monkeypatch.undo()
    assert main([*argv, "--resume"]) == 0  # and the advice works
    assert load_run(tmp_path / "r").iteration == 3


def test_an_interrupt_before_the_first_checkpoint_says_to_rerun(tmp_path, monkeypatch, capsys):
    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "fit_ensemble", stopped)
    assert main(["--logdir", str(tmp_path), "--iterations", "2", *FLAGS]) == 130
    assert capsys.readouterr().err.splitlines() == [
        "salved-train: interrupted before the first checkpoint (during the demos and the first fit); "
        "rerun the same command"
    ]


def _sigint_restored():
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a background shell may have started the tests ignoring it


@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_to_the_process_prints_one_line_and_exits_128_plus_it(tmp_path, signum, code):
    argv = ["--logdir", str(tmp_path), "--run-name", "r", "--iterations", "60", *FLAGS]
    run = subprocess.Popen(
        [sys.executable, "-m", "torchrl_salved.train", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_sigint_restored,
    )
    try:
        deadline = time.monotonic() + 240
        while not (tmp_path / "r" / "metrics.csv").exists() and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        run.send_signal(signum)
        out, err = run.communicate(timeout=120)
    finally:
        run.kill()
    assert run.returncode == code, err
    assert "Traceback" not in err and "leaked" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and LINE.fullmatch(lines[0]), err
    running, done = map(int, LINE.fullmatch(lines[0]).groups())
    assert running == done + 1 and load_run(tmp_path / "r").iteration == done

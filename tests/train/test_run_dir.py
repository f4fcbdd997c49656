"""Run folders: owned (marker), locked, restarted when they hold no checkpoint, atomic writes,
and every refusal of salved-train as one error line with exit 2."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_salved.config import get_preset
from torchrl_salved.run_dir import LOCK, MARKER, atomic_write, atomic_write_text
from torchrl_salved.train import loop
from torchrl_salved.train.cli import main
from torchrl_salved.train.logging import read_metrics
from torchrl_salved.train.loop import TIME_KEYS, load_run, train

FAST_FLAGS = ["--preset", "quick", "--iterations", "1", "--train.progress", "false", "--train.figures", "false"]


def _quick(method="salved", iterations=1, **train_changes):
    cfg = get_preset("quick")
    return dataclasses.replace(
        cfg,
        train=dataclasses.replace(
            cfg.train, method=method, iterations=iterations, progress=False, figures=False, **train_changes
        ),
    )


def _without_times(rows):
    return json.dumps([{k: v for k, v in row.items() if k not in TIME_KEYS} for row in rows])


def _cli(*argv, module="torchrl_salved.train", **kwargs):
    """Run a command line in a fresh interpreter (the environment, PYTHONPATH included, inherited)."""
    return subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True, timeout=300, **kwargs)


def _one_error_line(proc_or_err: str, prog: str = "salved-train") -> str:
    lines = proc_or_err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), proc_or_err
    assert "Traceback" not in proc_or_err
    return lines[0]


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# -- 1. another program's folder ---------------------------------------------------------
def test_another_programs_folder_is_refused_untouched(tmp_path):
    results = tmp_path / "proj" / "results"
    results.mkdir(parents=True)
    (results / "checkpoint.pt").write_bytes(b"my own checkpoint")
    (results / "metrics.csv").write_text("epoch,loss\n1,0.5\n")
    before = _snapshot(results)
    proc = _cli("--logdir", str(tmp_path / "proj"), "--run-name", "results", *FAST_FLAGS)
    assert proc.returncode == 2
    line = _one_error_line(proc.stderr)
    assert str(results) in line and "not a run folder" in line and "checkpoint.pt" in line
    assert _snapshot(results) == before and sorted(p.name for p in results.iterdir()) == [
        "checkpoint.pt",
        "metrics.csv",
    ]


def test_an_empty_folder_is_adopted_and_marked(tmp_path):
    (tmp_path / "r").mkdir()
    result = train(_quick("cem"), tmp_path, run_name="r")
    assert (result.run_dir / MARKER).is_file()
    assert json.loads((result.run_dir / MARKER).read_text())["program"] == "torchrl_salved.train"


def test_a_run_folder_of_an_earlier_version_is_resumed(tmp_path):
    cfg = _quick("cem", iterations=2)
    full = train(cfg, tmp_path / "ref", run_name="r")
    partial = train(
        dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, iterations=1)), tmp_path, run_name="r"
    )
    config = json.loads((partial.run_dir / "config.json").read_text())
    config["train"]["iterations"] = 2  # as if the earlier version was killed after iteration 1 of 2
    (partial.run_dir / "config.json").write_text(json.dumps(config))
    (partial.run_dir / MARKER).unlink()
    (partial.run_dir / LOCK).unlink()
    resumed = train(cfg, tmp_path, run_name="r", resume=True)
    assert _without_times(resumed.metrics) == _without_times(full.metrics)
    assert (partial.run_dir / MARKER).is_file()


# -- 2. one process per run folder -------------------------------------------------------
HOLD = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("run_dir", sys.argv[1])  # stdlib only: starts fast
run_dir = importlib.util.module_from_spec(spec)
spec.loader.exec_module(run_dir)
run_dir.RunFolder.acquire(sys.argv[2])
print("locked", flush=True)
time.sleep(120)
"""


def test_a_second_process_on_a_locked_folder_exits_at_once(tmp_path, capsys):
    import torchrl_salved.run_dir as run_dir_module

    first = train(_quick("cem"), tmp_path, run_name="r")
    before = _snapshot(first.run_dir)
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, run_dir_module.__file__, str(first.run_dir)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert (first.run_dir / LOCK).read_text().strip() == str(holder.pid)
        argv = ["--logdir", str(tmp_path), "--run-name", "r", "--method", "cem", "--resume", *FAST_FLAGS]
        assert main(argv) == 2
        assert f"in use by pid {holder.pid}" in _one_error_line(capsys.readouterr().err)
        with pytest.raises(ValueError, match=f"in use by pid {holder.pid}"):
            train(_quick("cem"), tmp_path, run_name="r", resume=True)
    finally:
        holder.send_signal(signal.SIGKILL)  # kill -9: the kernel releases its lock
        holder.wait()
    after = _snapshot(first.run_dir)
    assert {k: v for k, v in after.items() if k != LOCK} == {k: v for k, v in before.items() if k != LOCK}
    # released: the run can be continued again (nothing left to do: it is complete)
    again = train(_quick("cem"), tmp_path, run_name="r", resume=True).metrics
    assert json.dumps(again, sort_keys=True) == json.dumps(first.metrics, sort_keys=True)  # NaN-safe


# -- 3. a run that died before its first checkpoint --------------------------------------
@pytest.mark.parametrize("resume", [False, True])
def test_a_run_killed_before_its_first_checkpoint_starts_again(tmp_path, monkeypatch, resume):
    cfg = _quick("saved")
    reference = train(cfg, tmp_path / "ref")
    real_fit = loop.fit_ensemble

    def killed(*args, **kwargs):
        raise KeyboardInterrupt("killed during the first fit")

    monkeypatch.setattr(loop, "fit_ensemble", killed)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path, run_name="r")
    run_dir = tmp_path / "r"
    assert (run_dir / "config.json").exists() and not (run_dir / "checkpoint.pt").exists()
    monkeypatch.setattr(loop, "fit_ensemble", real_fit)
    again = train(cfg, tmp_path, run_name="r", resume=resume)  # the same command (or --resume)
    assert _without_times(again.metrics) == _without_times(reference.metrics)
    assert load_run(run_dir).iteration == 1


@pytest.mark.parametrize("backend,module", [("tensorboard", "tensorboard"), ("wandb", "wandb")])
def test_a_missing_logger_package_is_refused_before_anything_is_written(tmp_path, backend, module):
    try:
        __import__(module)
        pytest.skip(f"{module} is installed")
    except ImportError:
        pass
    with pytest.raises(ValueError, match=f"--logger {backend} needs the {module} package"):
        train(_quick("cem"), tmp_path / "logs", logger=backend)
    assert not (tmp_path / "logs").exists()


# -- writes: atomic, unique temporary names, a full disk ---------------------------------
def test_atomic_write_leaves_the_old_file_on_failure_and_no_temporary(tmp_path):
    path = tmp_path / "metrics.csv"
    atomic_write_text(path, "old\n")

    def half_then_fail(tmp):
        tmp.write_text("new, but incomplete")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        atomic_write(path, half_then_fail)
    assert path.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.csv"]
    names = []
    atomic_write(path, lambda tmp: names.append(tmp.name) or tmp.write_text("a"))
    atomic_write(path, lambda tmp: names.append(tmp.name) or tmp.write_text("b"))
    assert names[0] != names[1] and path.read_text() == "b"
    assert (path.stat().st_mode & 0o777) == 0o666 & ~_umask()


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_a_full_disk_leaves_the_last_checkpoint_valid(tmp_path, monkeypatch):
    """A file-size limit (``RLIMIT_FSIZE``) fails the write of checkpoint 1 the way a full disk
    would: a clear error, checkpoint 0 intact, and ``--resume`` finishes the run."""
    resource = pytest.importorskip("resource")
    cfg = _quick("salved")

    def killed(*args, **kwargs):
        raise KeyboardInterrupt("killed in the first episode")

    monkeypatch.setattr(loop, "run_episode", killed)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path, run_name="r")
    monkeypatch.undo()
    run_dir = tmp_path / "r"
    limit = (run_dir / "checkpoint.pt").stat().st_size + 1000  # checkpoint 1 holds 100 more transitions

    def small_disk():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    proc = _cli("--logdir", str(tmp_path), "--run-name", "r", "--resume", *FAST_FLAGS, preexec_fn=small_disk)
    assert proc.returncode == 1, proc.stderr
    line = _one_error_line(proc.stderr)
    assert "checkpoint.pt" in line and "is intact" in line
    assert load_run(run_dir).iteration == 0  # the previous checkpoint loads
    assert not [p for p in run_dir.iterdir() if p.name.endswith(".tmp")]
    resumed = train(cfg, tmp_path, run_name="r", resume=True)
    assert [r["iteration"] for r in resumed.metrics] == [1]
    assert [r["iteration"] for r in read_metrics(run_dir / "metrics.csv")] == [1]


# -- every refusal: one line, exit 2 -----------------------------------------------------
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("runs")
    train(_quick("cem"), logdir, run_name="done")
    return logdir


def _refusals(logdir: Path):
    (logdir / "a_file").write_text("")
    corrupt = logdir / "corrupt"
    if not corrupt.exists():
        corrupt.mkdir()
        for name in ("config.json", MARKER):
            (corrupt / name).write_bytes((logdir / "done" / name).read_bytes())
        (corrupt / "checkpoint.pt").write_bytes(b"not a checkpoint")
    base = ["--logdir", str(logdir), "--method", "cem", *FAST_FLAGS]
    cases = [
        ([*base, "--run-name", "done", "--seed", "5"], "another run's config"),
        ([*base, "--run-name", "done"], "already holds this run"),
        ([*base, "--run-name", "nothing", "--resume"], "holds no run"),
        ([*base, "--run-name", "corrupt", "--resume"], "corrupt"),
        ([*base, "--run-name", "../x"], "--run-name"),
        (["--logdir", str(logdir / "a_file"), *FAST_FLAGS], "--logdir"),
        ([*base, "--seed", "abc"], "--seed"),
        ([*base, "--lyapunov.lam", "inf"], "--lyapunov.lam"),
        ([*base, "--env.noise_scale", "inf"], "--env.noise_scale"),
        ([*base, "--dynamics.lr", "nan"], "--dynamics.lr"),
        ([*base, "--planner.min_variance", "inf"], "--planner.min_variance"),
        ([*base, "--train.certify_every", "1"], "--train.certify_every"),
        ([*base, "--device", "cuda:x"], "error: --device: "),  # the flag as typed
        ([*base, "--preset", "huge"], "--preset"),
    ]
    if not torch.cuda.is_available():
        cases.append(([*base, "--device", "cuda"], "--device"))
    return cases


def test_every_refusal_is_one_error_line_with_exit_2(finished_run, capsys):
    before = _snapshot(finished_run / "done")
    for argv, needle in _refusals(finished_run):
        try:
            code = main(argv)
        except SystemExit as stop:  # argparse's own refusals
            code = stop.code
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        assert needle in _one_error_line(err), (argv, err)
    assert _snapshot(finished_run / "done") == before
    assert not (finished_run / "nothing").exists()


@pytest.mark.parametrize(
    "argv,start,then",
    [
        (["--planner.num_candidates", "1"], "--planner.num_candidates: ", "planner.top_k = 2 is preset quick's"),
        (["--planner.top_k", "30"], "--planner.top_k: ", "num_candidates = 20"),
        (["--seed=-1"], "--seed: ", "seed must be >= 0"),
        (["--iterations", "-1"], "--iterations: ", "iterations must be >= 0"),
        (["--train.iterations", "-1"], "--train.iterations: ", "iterations must be >= 0"),
        (["--planner.planning_horizon", "101"], "--planner.planning_horizon: ", "exceeds env.max_steps (100)"),
        (["--env.max_steps", "3"], "--env.max_steps: ", "planner.planning_horizon = 5 is preset quick's"),
    ],
)
def test_a_refusal_names_the_flag_the_user_typed(tmp_path, capsys, argv, start, then):
    """The flag as typed (``--seed``, not ``--train.seed``), and for a check between two fields the
    one the user gave, not the preset's other one."""
    assert main(["--logdir", str(tmp_path), "--method", "cem", *FAST_FLAGS, *argv]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"salved-train: error: {start}") and then in line, line
    assert list(tmp_path.iterdir()) == []


def test_a_dangling_symbolic_link_is_refused_as_one(tmp_path, capsys):
    (tmp_path / "r").symlink_to(tmp_path / "gone")
    assert main(["--logdir", str(tmp_path), "--run-name", "r", "--method", "cem", *FAST_FLAGS]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "is a symbolic link to" in line and "gone" in line and "--run-name" in line and "File exists" not in line
    (tmp_path / "logs").symlink_to(tmp_path / "nowhere")
    assert main(["--logdir", str(tmp_path / "logs"), "--method", "cem", *FAST_FLAGS]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "--logdir" in line and "is a symbolic link to" in line and "File exists" not in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logs", "r"] and not (tmp_path / "gone").exists()


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs a user a read-only folder stops")
def test_a_read_only_logdir_is_refused_before_any_work(tmp_path, capsys):
    logdir = tmp_path / "ro"
    logdir.mkdir()
    logdir.chmod(0o500)
    try:
        assert main(["--logdir", str(logdir), "--method", "cem", *FAST_FLAGS]) == 2
        assert "--logdir" in _one_error_line(capsys.readouterr().err)
    finally:
        logdir.chmod(0o700)
    assert list(logdir.iterdir()) == []


def test_zero_iterations_names_no_missing_file(tmp_path, capsys):
    assert main(["--logdir", str(tmp_path), "--method", "cem", *FAST_FLAGS, "--iterations", "0"]) == 0
    out = capsys.readouterr().out
    assert "metrics: none" in out and "metrics.csv" not in out


@pytest.mark.slow
@pytest.mark.parametrize("method", ["salved", "cem"])
def test_kill_9_at_any_moment_then_resume_gives_the_uninterrupted_metrics(tmp_path, method):
    """A real ``kill -9`` of ``salved-train`` while it runs (after its first iteration, at
    whatever point it has reached), then ``--resume``: the metrics of a run never killed."""
    import time

    argv = ["--logdir", str(tmp_path), "--run-name", "r", "--method", method, *FAST_FLAGS, "--iterations", "4"]
    reference = train(_quick(method, iterations=4), tmp_path / "ref")
    run = subprocess.Popen(
        [sys.executable, "-m", "torchrl_salved.train", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 240
    while not (tmp_path / "r" / "metrics.csv").exists() and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    run.send_signal(signal.SIGKILL)
    run.wait()
    proc = _cli(*argv, "--resume")
    assert proc.returncode == 0, proc.stderr
    assert _without_times(read_metrics(tmp_path / "r" / "metrics.csv")) == _without_times(reference.metrics)
    assert _without_times(load_run(tmp_path / "r").metrics) == _without_times(reference.metrics)
    assert not [p for p in (tmp_path / "r").iterdir() if p.name.endswith(".tmp")]


def test_a_bug_inside_the_run_keeps_its_traceback(tmp_path, monkeypatch):
    """Only refusals (RunRefused) become one error line; a ValueError from a bug propagates."""

    def broken_fit(*args, **kwargs):
        raise ValueError("a genuine bug")

    monkeypatch.setattr(loop, "fit_ensemble", broken_fit)
    with pytest.raises(ValueError, match="a genuine bug"):
        main(["--logdir", str(tmp_path), "--method", "salved", *FAST_FLAGS])

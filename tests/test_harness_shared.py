"""Two ``salved-bench`` on one cells cache and one results folder: a cell held by another process
is waited for (then read from the cache), never failed; the run folder's lock is taken before the
folder is judged; the results folder is locked while a report is written."""

import json
import subprocess
import sys
import textwrap
import time

import pytest

from torchrl_salved.harness.benchmark import run_benchmark
from torchrl_salved.harness.grid import make_grid
from torchrl_salved.run_dir import LOCK, MARKER, RunFolder, RunInUse, folder_lock

BENCH = ["--preset", "quick", "--tasks", "pointbot1", "--methods", "cem", "--seeds", "2"]
BENCH += ["--set", "train.iterations=1", "--runner", "serial", "--no-figures", "--quiet"]

HOLD = textwrap.dedent(
    """
    import fcntl, os, sys, time
    from pathlib import Path
    folder = Path(sys.argv[1])
    folder.mkdir(parents=True, exist_ok=True)
    if sys.argv[2] == "folder":  # the folder itself, as folder_lock takes it
        fd = os.open(folder, os.O_RDONLY)
    else:  # a run folder's lock file, as RunFolder.acquire takes it (and the marker half written)
        fd = os.open(folder / "salved-run.lock", os.O_RDWR | os.O_CREAT)
        (folder / ".salved-run.json.x1y2.tmp").write_text("{")
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.pwrite(fd, f"{os.getpid()}\\n".encode(), 0) if sys.argv[2] != "folder" else None
    print("locked", flush=True)
    time.sleep(float(sys.argv[3]))
    """
)
"""Holds a lock for ``argv[3]`` seconds, then exits (stdlib only: it starts fast)."""


def _hold(path, what: str, seconds: float) -> subprocess.Popen:
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(path), what, str(seconds)], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout.readline().strip() == "locked"
    return holder


def test_two_benches_started_together_on_one_cache_and_out_both_finish(tmp_path):
    argv = [
        sys.executable,
        "-m",
        "torchrl_salved.harness",
        *BENCH,
        "--cache",
        str(tmp_path / "c"),
        "--out",
        str(tmp_path / "o"),
    ]
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = []
    try:
        for proc in procs:
            outs.append(proc.communicate(timeout=300))
    finally:
        for proc in procs:
            proc.kill()
    for proc, (out, err) in zip(procs, outs):
        assert proc.returncode == 0, err
        assert "failed" not in out + err and "Traceback" not in err
    report = json.loads((tmp_path / "o" / "results.json").read_text())
    assert sorted(cell["seed"] for cell in report["cells"]) == [0, 1]
    assert all(cell["status"] in ("ran", "cached") for cell in report["cells"])
    assert "pointbot1" in (tmp_path / "o" / "results.md").read_text()
    assert not [p for p in (tmp_path / "o").iterdir() if p.name.endswith(".tmp")]


def test_a_cell_held_by_another_process_is_waited_for(tmp_path, capsys):
    cell = make_grid("quick", ["pointbot1"], ["cem"], [0], ["train.iterations=1"])[0]
    holder = _hold(tmp_path / "c" / cell.key, "run", 3.0)
    try:
        result = run_benchmark(
            "quick",
            ["pointbot1"],
            ["cem"],
            [0],
            ["train.iterations=1"],
            out=tmp_path / "o",
            cache=tmp_path / "c",
            runner="serial",
            figures=False,
            verbose=False,
        )
    finally:
        holder.kill()
        holder.wait()
    assert [r.status for r in result.results] == ["ran"] and result.exit_code == 0
    assert f"is in use by pid {holder.pid}; waiting for it" in capsys.readouterr().err
    assert [row["iteration"] for row in result.results[0].metrics] == [1]


def test_a_folder_another_process_is_making_is_in_use_not_foreign(tmp_path):
    """Its lock is taken before it is judged: a lock held and a half-written marker, no marker yet."""
    holder = _hold(tmp_path / "r", "run", 60.0)
    try:
        with pytest.raises(RunInUse, match=f"in use by pid {holder.pid}"):
            RunFolder.acquire(tmp_path / "r")
    finally:
        holder.kill()
        holder.wait()
    with RunFolder.acquire(tmp_path / "r") as folder:  # its maker died: the folder is taken, the marker made
        assert sorted(p.name for p in folder.path.iterdir()) == sorted([LOCK, MARKER])


def test_a_report_waits_while_another_process_writes_into_the_same_out(tmp_path):
    def fake_cell(cell, cache_dir):
        from torchrl_salved.harness.grid import CellResult

        rows = [{"iteration": 1, "cost": 50.0, "success": 1.0, "violation": 0.0}]
        return CellResult(cell.task, cell.method, cell.seed, cell.key, str(cache_dir / cell.key), "ran", rows)

    holder = _hold(tmp_path / "o", "folder", 2.0)
    t0 = time.monotonic()
    try:
        run_benchmark(
            "quick",
            ["pointbot1"],
            ["cem"],
            [0],
            out=tmp_path / "o",
            cache=tmp_path / "c",
            runner="serial",
            cell_fn=fake_cell,
            figures=False,
            verbose=False,
        )
        waited = time.monotonic() - t0  # the report was written after the other writer let go
    finally:
        holder.kill()
        holder.wait()
    assert waited > 1.0 and (tmp_path / "o" / "results.md").exists()
    with folder_lock(tmp_path / "o"):  # and the lock is free again
        pass

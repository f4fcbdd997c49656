"""SIGTERM to ``salved-bench`` stops its pool workers too: none is left training a cell (and then a
queued one) with the code it was started with."""

import os
import signal
import subprocess
import sys
import time


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigterm_to_salved_bench_stops_the_worker_that_runs_a_cell(tmp_path):
    cache = tmp_path / "cache"
    cmd = [
        sys.executable,
        "-m",
        "torchrl_salved.harness",
        "--preset",
        "quick",
        "--tasks",
        "pointbot1",
        "--methods",
        "cem",
        "--seeds",
        "2",
        "--set",
        "train.iterations=200",
        "--workers",
        "1",
        "--cache",
        str(cache),
        "--out",
        str(tmp_path / "out"),
        "--no-figures",
        "--quiet",
    ]
    bench = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pid, deadline = None, time.monotonic() + 180
    while pid is None and time.monotonic() < deadline and bench.poll() is None:
        for lock in cache.glob("*/salved-run.lock"):  # the worker's PID, once it holds its cell
            text = lock.read_text().strip()
            pid = int(text) if text.isdigit() else None
        time.sleep(0.2)
    assert pid is not None and pid != bench.pid, "no worker started a cell"
    bench.send_signal(signal.SIGTERM)
    bench.wait(timeout=60)
    deadline = time.monotonic() + 30
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    alive = _alive(pid)
    if alive:
        os.kill(pid, signal.SIGKILL)
    assert not alive, "the worker kept running after salved-bench was terminated"
    assert bench.returncode != 0

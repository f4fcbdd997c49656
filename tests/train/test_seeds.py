"""Seeds: every seed the command lines accept runs the whole run (and resumes); a seed out of
range is refused before any work, naming the flag; a seed whose streams fitted before gives the
same numbers, bit for bit."""

import dataclasses
import json

import pytest
import torch

from torchrl_salved.config import get_preset
from torchrl_salved.seeds import MAX_SEED, stream_seed
from torchrl_salved.train import loop
from torchrl_salved.train.cli import main
from torchrl_salved.train.loop import TIME_KEYS, load_run, train

FLAGS = ["--preset", "quick", "--train.progress", "false", "--train.figures", "false"]
TIMESTAMP = 1734680000000
"""A millisecond timestamp, as a user might pass for a fresh seed."""


def _quick(method, seed, iterations=1):
    cfg = get_preset("quick")
    return dataclasses.replace(
        cfg,
        train=dataclasses.replace(
            cfg.train, method=method, seed=seed, iterations=iterations, progress=False, figures=False
        ),
    )


def _without_times(rows):
    return json.dumps([{k: v for k, v in row.items() if k not in TIME_KEYS} for row in rows])


def test_stream_seed_keeps_every_seed_torch_takes_and_maps_the_rest_into_63_bits():
    for value in (0, 1, 2**32, 2**63, 2**64 - 1):
        assert stream_seed(value) == value
    for value in (2**64, (MAX_SEED * 1000 + 14) * 1_000_003 + 7, 10**40):
        mapped = stream_seed(value)
        assert 0 <= mapped < 2**63 and mapped == stream_seed(value)
        torch.Generator().manual_seed(mapped)  # a valid torch seed
    assert stream_seed(2**64) != stream_seed(2**64 + 1)


@pytest.mark.parametrize("seed", [0, 7, 2**32, 18_446_688_733])
def test_a_seed_whose_streams_fitted_keeps_them_exactly(seed):
    """The streams of every seed that worked before are seeded with the same integers as before
    (``seed * 1000 + k`` and ``(seed * 1000 + 14) * 1_000_003 + iteration``): the same numbers."""
    rngs = loop._Rngs.from_seed(seed, torch.device("cpu"))
    assert [g.initial_seed() for g in (rngs.fit, rngs.planner, rngs.model_env)] == [
        seed * 1000 + 11,
        seed * 1000 + 12,
        seed * 1000 + 13,
    ]
    with loop._episode_rng(seed, 0, torch.device("cpu")):
        assert torch.initial_seed() == (seed * 1000 + 14) * 1_000_003


def test_a_run_with_a_seed_that_fitted_gives_the_numbers_of_the_unmapped_derivation(tmp_path, monkeypatch):
    """Seed 0 end to end: the metrics with :func:`stream_seed` are those with the bare formulas
    (the derivation before it), bit for bit."""
    cfg = _quick("salved", 0)
    mapped = train(cfg, tmp_path / "mapped").metrics
    monkeypatch.setattr(loop, "stream_seed", lambda value: value)
    bare = train(cfg, tmp_path / "bare").metrics
    assert _without_times(mapped) == _without_times(bare)


@pytest.mark.parametrize("method,seed", [("cem", 0), ("cem", 2**32), ("salved", MAX_SEED), ("cem", TIMESTAMP)])
def test_every_accepted_seed_runs_the_whole_run(tmp_path, capsys, method, seed):
    argv = ["--logdir", str(tmp_path), "--method", method, "--seed", str(seed), "--iterations", "1", *FLAGS]
    assert main(argv) == 0, capsys.readouterr().err
    assert "iterations: 1" in capsys.readouterr().out
    assert load_run(tmp_path / f"pointbot2-{method}-quick-s{seed}").iteration == 1


@pytest.mark.parametrize("seed", [MAX_SEED, TIMESTAMP])
def test_a_large_seed_resumes_to_the_uninterrupted_metrics(tmp_path, monkeypatch, seed):
    cfg = _quick("cem", seed, iterations=2)
    reference = train(cfg, tmp_path / "ref").metrics
    real_episode = loop.run_episode
    calls = []

    def killed_in_the_second_episode(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real_episode(*args, **kwargs)

    monkeypatch.setattr(loop, "run_episode", killed_in_the_second_episode)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path, run_name="r")
    monkeypatch.undo()
    resumed = train(cfg, tmp_path, run_name="r", resume=True).metrics
    assert _without_times(resumed) == _without_times(reference)


@pytest.mark.parametrize("flag", ["--seed", "--train.seed"])
@pytest.mark.parametrize("seed", [2**63, 2**64, 99999999999999999999, -1])
def test_a_seed_out_of_range_is_refused_before_any_work_naming_the_flag_typed(tmp_path, capsys, flag, seed):
    argv = ["--logdir", str(tmp_path / "runs"), "--method", "cem", flag, str(seed), *FLAGS]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"salved-train: error: {flag}: ") and "2**63" not in err[0], err
    assert f"<= {MAX_SEED}, got {seed}" in err[0]
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("seeds", [f"{2**63},", f"0,{2**64}", "-1,"])
def test_bench_refuses_a_seed_out_of_range_naming_seeds(tmp_path, capsys, seeds):
    from torchrl_salved.harness.cli import main as bench

    with pytest.raises(SystemExit) as stop:
        bench(
            ["--preset", "quick", "--tasks", "pointbot1", "--methods", "cem", f"--seeds={seeds}"]
            + ["--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c")]
        )
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and err[0].startswith(f"salved-bench: error: --seeds {seeds}: ")
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()

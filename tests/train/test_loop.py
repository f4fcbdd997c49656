"""The training loop end to end on the quick preset: methods, buffer, resume, bad input."""

import dataclasses
import json

import pytest
import torch

from torchrl_salved.build import make_task, resolve_config
from torchrl_salved.config import get_preset
from torchrl_salved.train import loop
from torchrl_salved.train.logging import read_metrics
from torchrl_salved.train.loop import TIME_KEYS, load_run, train


def _quick(method="salved", iterations=2, **train_changes):
    cfg = get_preset("quick")
    return dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, method=method, iterations=iterations, progress=False, **train_changes)
    )


def _without_times(rows):
    """Rows without wall times, as JSON text (so NaN equals NaN)."""
    return json.dumps([{k: v for k, v in row.items() if k not in TIME_KEYS} for row in rows])


@pytest.mark.parametrize("method", ["salved", "saved", "cem", "oracle"])
def test_quick_preset_runs_end_to_end(tmp_path, method):
    result = train(_quick(method, figures=False), logdir=tmp_path)
    assert [r["iteration"] for r in result.metrics] == [1, 2]
    for row in result.metrics:
        assert 0 <= row["cost"] <= 200 and row["success"] in (0.0, 1.0) and row["violation"] in (0.0, 1.0)
        assert row["time_episode"] > 0
    assert (result.run_dir / "config.json").exists()
    assert json.dumps(read_metrics(result.run_dir / "metrics.csv")) == json.dumps(result.metrics)
    # TorchRL's CSVLogger wrote one file per scalar
    assert (result.run_dir / "logs" / "scalars" / "cost.csv").read_text().count("\n") == 2
    if method != "oracle":
        assert result.metrics[-1]["model_holdout_mse"] < 1.0
    if method == "salved":
        assert "l_s" in result.metrics[-1] and "decrease_cost" in result.metrics[-1]


def test_buffer_holds_exactly_the_demos_and_episodes(tmp_path):
    cfg = _quick("saved", figures=False)
    result = train(cfg, logdir=tmp_path)
    record = load_run(result.run_dir)
    rows = record.transitions
    demos, steps = cfg.env.num_demos, cfg.env.max_steps
    assert rows.shape == ((demos + 2) * steps,)
    assert rows["episode"].tolist() == sum(([i] * steps for i in range(demos + 2)), [])
    assert rows["is_demo"][: demos * steps].all() and not rows["is_demo"][demos * steps :].any()
    costs = -rows["next", "reward"][demos * steps :].reshape(2, steps).sum(-1)
    assert costs.tolist() == [r["cost"] for r in result.metrics]
    # the goal metrics of each row are those of its episode's states
    obs = rows["observation"][demos * steps :].reshape(2, steps, 4)
    paths = torch.cat([obs[:, :1], rows["next", "observation"][demos * steps :].reshape(2, steps, 4)], 1)
    for path, row in zip(paths, result.metrics):
        expected = loop.episode_metrics(path, cfg.env.task)
        assert set(expected) == {
            "success",
            "reached",
            "steps_to_goal",
            "goal_exits",
            "entered_layout_difference",
        }  # pointbot2
        assert json.dumps(expected) == json.dumps({k: row[k] for k in expected})
        assert row["reached"] >= row["success"]
    assert record.iteration == 2 and record.config == resolve_config(cfg, make_task(cfg))  # the threshold written in


def test_same_seed_same_metrics(tmp_path):
    a = train(_quick("salved", figures=False), logdir=tmp_path / "a")
    b = train(_quick("salved", figures=False), logdir=tmp_path / "b")
    assert _without_times(a.metrics) == _without_times(b.metrics)


def test_resume_after_a_kill_mid_iteration_gives_identical_metrics(tmp_path, monkeypatch):
    cfg = _quick("salved", iterations=3, figures=False)
    reference = train(cfg, logdir=tmp_path / "ref")

    real_fit = loop.fit_ensemble
    calls = {"n": 0}

    def dies_in_iteration_two(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # first fit, after iteration 1, then mid-iteration 2
            raise KeyboardInterrupt("killed")
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(loop, "fit_ensemble", dies_in_iteration_two)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, logdir=tmp_path / "run", run_name="r")
    assert [r["iteration"] for r in read_metrics(tmp_path / "run" / "r" / "metrics.csv")] == [1]
    monkeypatch.setattr(loop, "fit_ensemble", real_fit)
    resumed = train(cfg, logdir=tmp_path / "run", run_name="r", resume=True)
    assert _without_times(resumed.metrics) == _without_times(reference.metrics)
    rows = read_metrics(tmp_path / "run" / "r" / "metrics.csv")
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert (tmp_path / "run" / "r" / "logs" / "scalars" / "cost.csv").read_text().count("\n") == 3


def test_bad_run_folders_are_refused_and_left_alone(tmp_path):
    cfg = _quick("cem", iterations=1, figures=False)
    result = train(cfg, logdir=tmp_path, run_name="r")
    with pytest.raises(ValueError, match="already holds this run"):
        train(cfg, logdir=tmp_path, run_name="r")
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=5))
    with pytest.raises(ValueError, match="another run's config.*train.seed"):
        train(other, logdir=tmp_path, run_name="r")
    with pytest.raises(ValueError, match="holds no run"):
        train(cfg, logdir=tmp_path, run_name="nothing", resume=True)
    ckpt = result.run_dir / "checkpoint.pt"
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        train(cfg, logdir=tmp_path, run_name="r", resume=True)
    assert ckpt.read_bytes() == b"not a checkpoint"
    assert json.loads((result.run_dir / "config.json").read_text())["train"]["seed"] == 0
    torch.save({"iteration": 1}, ckpt)
    with pytest.raises(ValueError, match="missing"):
        train(cfg, logdir=tmp_path, run_name="r", resume=True)


def test_figures_are_written(tmp_path):
    pytest.importorskip("matplotlib")
    result = train(_quick("salved", iterations=1), logdir=tmp_path)
    names = sorted(p.name for p in result.figures)
    assert names == ["cost.png", "trajectories.png", "value.png"]
    assert all(p.stat().st_size > 5000 for p in result.figures)


def test_cli_main_runs_and_prints_where_results_are(tmp_path, capsys):
    from torchrl_salved.train.cli import main

    assert (
        main(
            [
                "--preset",
                "quick",
                "--logdir",
                str(tmp_path),
                "--method",
                "oracle",
                "--iterations",
                "1",
                "--train.progress",
                "false",
                "--train.figures",
                "false",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "run folder:" in out and "metrics:" in out


def test_optional_certificate_after_iterations(tmp_path):
    result = train(_quick("salved", iterations=2, figures=False, certify_every=2), logdir=tmp_path)
    rows = (result.run_dir / "certificate.csv").read_text().strip().splitlines()
    assert len(rows) == 2  # header + one certificate, after iteration 2
    assert json.loads((result.run_dir / "certificate.json").read_text())


REPRO = """
import dataclasses, json, sys
import torch
torch.set_num_threads(1)
from torchrl_salved.config import get_preset
from torchrl_salved.train.loop import TIME_KEYS, train
cfg = get_preset("quick")
out = {}
for method in ("salved", "saved", "cem", "oracle"):
    run = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, method=method, iterations=1, seed=3,
                                                             progress=False, figures=False))
    rows = train(run, sys.argv[1], run_name=method).metrics
    out[method] = [{k: v for k, v in row.items() if k not in TIME_KEYS} for row in rows]
print(json.dumps(out))
"""


def test_every_method_is_reproducible_in_separate_processes(tmp_path):
    """Each method twice, each time in a fresh interpreter (whose global RNG starts from a
    different seed): the same metrics, ``cem`` (TorchRL's ``CEMPlanner``, global RNG) included."""
    import subprocess
    import sys

    procs = [
        subprocess.Popen([sys.executable, "-c", REPRO, str(tmp_path / name)], stdout=subprocess.PIPE, text=True)
        for name in ("a", "b")
    ]
    outs = [json.loads(p.communicate(timeout=300)[0].strip().splitlines()[-1]) for p in procs]  # TorchRL logs first
    assert all(p.returncode == 0 for p in procs)
    assert list(outs[0]) == ["salved", "saved", "cem", "oracle"]
    for method in outs[0]:
        assert json.dumps(outs[0][method]) == json.dumps(outs[1][method]), method  # as text: NaN equals NaN
        assert len(outs[0][method]) == 1 and "model_holdout_mse" in outs[0][method][0] or method == "oracle"


def test_episode_rng_is_seeded_per_iteration_and_restores_the_callers():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    with loop._episode_rng(3, 0, torch.device("cpu")):
        a = torch.rand(2)
    assert torch.equal(torch.rand(3), expected)  # the caller's stream goes on as if nothing happened
    with loop._episode_rng(3, 0, torch.device("cpu")):
        b = torch.rand(2)
    with loop._episode_rng(3, 1, torch.device("cpu")):
        c = torch.rand(2)
    with loop._episode_rng(4, 0, torch.device("cpu")):
        d = torch.rand(2)
    assert torch.equal(a, b) and not torch.equal(a, c) and not torch.equal(a, d)

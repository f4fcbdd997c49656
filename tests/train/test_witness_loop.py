"""The witness policy in the loop: fitted from its own generator, logged, checkpointed, resumed,
loaded by certify, and used by the planner only when ``planner.witness`` asks for it."""

import dataclasses
import itertools
import json

import pytest
import torch

from torchrl_salved.certify import load_run_models
from torchrl_salved.config import get_preset
from torchrl_salved.models import WitnessPolicy
from torchrl_salved.train import loop
from torchrl_salved.train.cli import build_parser, config_from_args
from torchrl_salved.train.logging import read_metrics
from torchrl_salved.train.loop import TIME_KEYS, train

WITNESS_KEYS = {"witness_action_mse", "witness_steps"}


def _quick(method="salved", iterations=2, planner=None, **witness):
    cfg = get_preset("quick")
    return dataclasses.replace(
        cfg,
        train=dataclasses.replace(cfg.train, method=method, iterations=iterations, progress=False, figures=False),
        planner=dataclasses.replace(cfg.planner, **(planner or {})),
        witness=dataclasses.replace(cfg.witness, **witness),
    )


def _interrupt():
    raise KeyboardInterrupt("killed")


def _killed_at(call: int, real):
    """``real``, interrupted at its ``call``-th call (from 1)."""
    count = itertools.count(1)
    return lambda *args, **kwargs: _interrupt() if next(count) == call else real(*args, **kwargs)


def _columns(rows, names):
    """The ``names`` columns of the rows but the wall times, as JSON text (NaN equals NaN)."""
    return json.dumps([{k: row[k] for k in names if k not in TIME_KEYS} for row in rows])


@pytest.mark.parametrize("method", ["salved", "oracle"])
def test_fitting_the_witness_changes_no_other_metric_of_the_run(tmp_path, method):
    off = train(_quick(method, enabled=False), logdir=tmp_path / "off")
    on = train(_quick(method), logdir=tmp_path / "on")  # on by default for salved and oracle
    old = [k for k in off.metrics[0] if k not in TIME_KEYS]
    assert not WITNESS_KEYS & set(old)
    assert set(on.metrics[0]) - set(off.metrics[0]) == WITNESS_KEYS
    assert _columns(read_metrics(on.run_dir / "metrics.csv"), old) == _columns(
        read_metrics(off.run_dir / "metrics.csv"), old
    )
    # quick: 20 epochs of ceil(100 episode rows / 256) = 1 step each, on the episodes alone
    assert [row["witness_steps"] for row in on.metrics] == [20.0, 20.0]
    assert all(0 <= row["witness_action_mse"] < 8 for row in on.metrics)  # actions in [-1, 1]^2
    assert (on.run_dir / "logs" / "scalars" / "witness_action_mse.csv").read_text().count("\n") == 2
    ckpt = torch.load(on.run_dir / "checkpoint.pt", weights_only=False)
    assert (
        "witness" in ckpt["models"]
        and "witness" not in torch.load(off.run_dir / "checkpoint.pt", weights_only=False)["models"]
    )


def test_the_witness_is_resumed_and_loaded_by_certify_and_an_old_checkpoint_still_loads(tmp_path, monkeypatch):
    cfg = _quick(iterations=3)
    full = train(cfg, logdir=tmp_path, run_name="full")
    for name in ("part", "old"):  # killed in the witness fit after iteration 2 (fits: demos, 1, 2)
        monkeypatch.setattr(loop, "_fit_witness", _killed_at(3, loop._fit_witness))
        with pytest.raises(KeyboardInterrupt):
            train(cfg, logdir=tmp_path, run_name=name)
        monkeypatch.undo()
    resumed = train(cfg, logdir=tmp_path, run_name="part", resume=True)
    assert _columns(resumed.metrics, full.metrics[0]) == _columns(full.metrics, full.metrics[0])
    a, b = load_run_models(full.run_dir), load_run_models(tmp_path / "part")
    assert isinstance(a.witness, WitnessPolicy)
    for x, y in zip(a.witness.state_dict().values(), b.witness.state_dict().values()):
        assert torch.equal(x, y)
    # the checkpoint of iteration 1 as one written before the witness existed: no "witness" weights
    old = tmp_path / "old"
    ckpt = torch.load(old / "checkpoint.pt", weights_only=False)
    del ckpt["models"]["witness"]
    torch.save(ckpt, old / "checkpoint.pt")
    assert load_run_models(old).witness is None  # reported as not fitted
    again = train(cfg, logdir=tmp_path, run_name="old", resume=True)  # fitted at once on the resumed buffer
    names = [k for k in full.metrics[0] if k not in TIME_KEYS and k not in WITNESS_KEYS]
    assert _columns(again.metrics, names) == _columns(full.metrics, names)
    assert WITNESS_KEYS <= set(again.metrics[-1]) and load_run_models(old).witness is not None


def test_the_planner_uses_the_witness_only_when_asked(tmp_path):
    plain = train(_quick(), logdir=tmp_path / "plain")
    used = train(_quick(planner={"witness": "witness"}), logdir=tmp_path / "used")
    assert [r["cost"] for r in used.metrics] != [r["cost"] for r in plain.metrics] or any(
        r["fallbacks"] != s["fallbacks"] for r, s in zip(used.metrics, plain.metrics)
    )
    from torchrl_salved.build import make_model_env, make_models, make_planner, make_task_env

    cfg = _quick(planner={"witness": "witness"})
    models = make_models(cfg)
    env = make_model_env(cfg, models.ensemble, make_task_env(cfg, seed=0), torch.Generator().manual_seed(0))
    assert make_planner(cfg, env, models.value, models.safe_set, witness=models.witness).witness is models.witness
    assert make_planner(_quick(), env, models.value, models.safe_set, witness=models.witness).witness is None


@pytest.mark.parametrize("method", ["salved", "oracle"])
def test_the_decrease_loss_runs_through_the_model_or_the_true_dynamics(tmp_path, method):
    result = train(_quick(method, iterations=1, decrease_weight=1.0), logdir=tmp_path)
    assert 0 <= result.metrics[0]["witness_decrease_fraction"] <= 1


def test_witness_flags_and_refusals():
    cfg = config_from_args(build_parser("quick").parse_args(["--witness.hidden", "8", "--witness.data", "all"]))
    assert (cfg.witness.hidden, cfg.witness.data, cfg.fits_witness) == (8, "all", True)
    assert (
        not _quick("saved").fits_witness
        and not _quick("cem").fits_witness
        and _quick("saved", enabled=True).fits_witness
    )
    with pytest.raises(ValueError, match="hidden must be"):
        _quick(hidden=65)
    with pytest.raises(ValueError, match="data must be one of"):
        _quick(data="demos")
    with pytest.raises(ValueError, match="planner.witness 'witness' needs a fitted witness"):
        _quick(enabled=False, planner={"witness": "witness"})
    with pytest.raises(ValueError, match="planner.witness 'witness' needs a fitted witness"):
        _quick("cem", enabled=True, planner={"witness": "witness"})
    with pytest.raises(ValueError, match="witness must be one of"):
        _quick(planner={"witness": "lqr"})

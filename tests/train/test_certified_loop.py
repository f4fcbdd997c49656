"""Certified SALVED in the loop: off by default (every metric and cache key unchanged), logged when
on, checkpointed and resumed bit for bit, and refused where it cannot run."""

import dataclasses
import hashlib
import itertools
import json

import pytest
import torch

from torchrl_salved.config import ExperimentConfig, config_to_dict, get_preset
from torchrl_salved.harness.grid import config_hash
from torchrl_salved.train import certified as certified_module
from torchrl_salved.train.loop import TIME_KEYS, train

CERTIFIED_KEYS = {
    "certified_found",
    "certified_violating",
    "certified_starts_inside",
    "certified_rho",
    "certified_loss",
}
VERIFY_KEYS = {"certified_verified", "certified_verify_boxes", "certified_level"}
REPLACED_KEYS = {
    "value_loss",
    "l_s",
    "decrease_inside",
    "decrease_outside",
    "decrease_cost",
    "value_median",
    "value_diverged",
    "witness_action_mse",
    "witness_steps",
}


def _quick(iterations=2, method="salved", **certified):
    cfg = get_preset("quick")
    options = dict(enabled=True, steps=5, pgd_samples=64, pgd_steps=2, buffer_size=32, verify_max_boxes=64)
    options.update(certified)
    return dataclasses.replace(
        cfg,
        train=dataclasses.replace(cfg.train, method=method, iterations=iterations, progress=False, figures=False),
        certified=dataclasses.replace(cfg.certified, **options),
    )


def _columns(rows, names):
    return json.dumps([{k: row[k] for k in names if k not in TIME_KEYS} for row in rows])


def test_the_default_config_hashes_as_before_the_certified_options():
    for cfg in (get_preset("fast"), ExperimentConfig()):
        data = config_to_dict(cfg)
        del data["certified"]
        del data["planner"]["proven_set"]
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        assert config_hash(cfg) == hashlib.sha256(text.encode()).hexdigest()
    on = dataclasses.replace(
        get_preset("fast"), certified=dataclasses.replace(get_preset("fast").certified, enabled=True)
    )
    assert config_hash(on) != config_hash(get_preset("fast"))


def test_a_certified_run_logs_its_search_and_the_verifier_and_leaves_the_episode_metrics_of_iteration_one(tmp_path):
    plain = train(_quick(enabled=False), logdir=tmp_path / "plain")
    cert = train(_quick(verify_every=1), logdir=tmp_path / "cert")
    assert set(cert.metrics[0]) - set(plain.metrics[0]) == CERTIFIED_KEYS | VERIFY_KEYS
    assert set(plain.metrics[0]) - set(cert.metrics[0]) == REPLACED_KEYS  # its fit replaces those refits
    # the first episode is planned with the value of the first fit, which certified training changed
    for row in cert.metrics:
        assert row["certified_rho"] > 0 and 0 <= row["certified_starts_inside"] <= 1
        assert row["certified_verified"] in (0.0, -1.0, 1.0) and row["certified_verify_boxes"] >= 1
    state = torch.load(cert.run_dir / "checkpoint.pt", weights_only=False)
    assert state["certified"]["buffer"]["states"].shape[0] <= 32 + 2  # capped, plus the verifier's finds
    assert "certified" not in torch.load(plain.run_dir / "checkpoint.pt", weights_only=False)


def test_a_certified_run_resumes_to_the_uninterrupted_metrics(tmp_path, monkeypatch):
    cfg = _quick(iterations=3, verify_every=2)
    full = train(cfg, logdir=tmp_path, run_name="full")
    real = certified_module.CertifiedTraining.refit
    count = itertools.count(1)

    def killed(self, *args, **kwargs):  # killed in the certified fit after iteration 2 (fits: demos, 1, 2)
        if next(count) == 3:
            raise KeyboardInterrupt("killed")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(certified_module.CertifiedTraining, "refit", killed)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, logdir=tmp_path, run_name="part")
    monkeypatch.undo()
    resumed = train(cfg, logdir=tmp_path, run_name="part", resume=True)
    assert _columns(resumed.metrics, full.metrics[0]) == _columns(full.metrics, full.metrics[0])


@pytest.mark.parametrize(
    "change, match",
    [
        (
            lambda c: dataclasses.replace(c, train=dataclasses.replace(c.train, method="saved")),
            "certified.enabled needs",
        ),
        (
            lambda c: dataclasses.replace(c, witness=dataclasses.replace(c.witness, enabled=False)),
            "certified.enabled needs",
        ),
        (
            lambda c: dataclasses.replace(
                c,
                train=dataclasses.replace(c.train, method="oracle"),
                certified=dataclasses.replace(c.certified, dynamics="model"),
            ),
            "needs a learned model",
        ),
        (
            lambda c: dataclasses.replace(
                c,
                planner=dataclasses.replace(c.planner, witness="witness", proven_set="terminal"),
                certified=dataclasses.replace(c.certified, verify_every=0),
            ),
            "takes its level from the exact verifier",
        ),
        (lambda c: dataclasses.replace(c.certified, slack=-1.0), "slack"),
        (lambda c: dataclasses.replace(c.certified, dynamics="learned"), "dynamics must be one of"),
        (lambda c: dataclasses.replace(c.certified, goal_terminal="yes"), "goal_terminal must be true or false"),
        (lambda c: dataclasses.replace(c.certified, condition_weight=0.0), "condition_weight"),
    ],
)
def test_impossible_certified_configs_are_refused_by_name(change, match):
    with pytest.raises(ValueError, match=match):
        change(_quick())


def test_the_model_dynamics_and_the_proven_set_run_end_to_end(tmp_path):
    cfg = _quick(dynamics="model", verify_every=1)
    cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, witness="witness", proven_set="terminal"))
    result = train(cfg, logdir=tmp_path)
    assert all("proven_fallbacks" in row and row["proven_fallbacks"] >= 0 for row in result.metrics)
    assert all(row["certified_verified"] != 1.0 for row in result.metrics)  # quick: nothing is proven
    assert all(row["proven_fallbacks"] == 0 for row in result.metrics)  # so no level constrains the planner


def _fake_verifier(outcomes, calls):
    """``verify_level`` replaced by a script of outcomes (the bookkeeping under test, not the proof)."""
    from torchrl_salved.certify.exact import LevelCheck

    def verify(system, value, policy, rho, **kwargs):
        calls.append(rho)
        status = outcomes[len(calls) - 1]
        if status == "proven":
            return LevelCheck(rho, "proven", 1, 0.0)
        x = torch.zeros(4, dtype=torch.float64)  # the goal state: its successor refutes the level
        reason = "from the goal, x+ leaves G with V(x+) > rho"
        return LevelCheck(rho, "refuted", 1, 0.0, x, x.clone(), reason, 0.0, x[None], x[None].clone())

    return verify


def test_a_growing_level_and_a_proof_that_only_holds_until_the_next_fit(tmp_path, monkeypatch):
    levels, calls = [], []
    monkeypatch.setattr(certified_module, "verify_level", _fake_verifier(["proven", "refuted", "proven"], calls))
    monkeypatch.setattr(certified_module, "_successor_value", lambda *args: 5.0)
    from torchrl_salved.planners import SafeCEMPlanner

    real = SafeCEMPlanner.set_proven_level

    def record(self, level):
        levels.append(level)
        return real(self, level)

    monkeypatch.setattr(SafeCEMPlanner, "set_proven_level", record)
    cfg = _quick(iterations=3, verify_every=1, level=1.0, level_growth=2.0)
    cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, witness="witness", proven_set="terminal"))
    result = train(cfg, logdir=tmp_path)
    # iteration 1 proves 1 (the level doubles), iteration 2 is refuted by a goal state whose successor
    # has V = 5 (the level rises to 2 x 5), iteration 3 proves 10
    assert calls == [1.0, 2.0, 10.0]
    assert [row["certified_level"] for row in result.metrics] == [1.0, 2.0, 10.0]
    assert [row["certified_rho"] for row in result.metrics] == [1.0, 2.0, 10.0]  # each fit trains at the level
    # the planner is constrained only by a proof of the V and witness it plans with: after the start
    # (nothing proven), after each verification; a refit in between voids the proof
    assert levels == [None, 1.0, None, 10.0]
    state = torch.load(result.run_dir / "checkpoint.pt", weights_only=False)["certified"]
    assert state["level"] == 20.0 and state["proven_level"] == 10.0 and state["proof_current"] is True


def test_the_successor_value_of_a_counterexample_is_v_after_one_closed_loop_step():
    from torchrl_salved.certify.exact import LevelCheck
    from torchrl_salved.certify.quadratic import QuadraticValue
    from torchrl_salved.certify.systems import pointbot_system

    system = pointbot_system(1, -torch.full((4,), 5.0), torch.full((4,), 5.0), disturbance=0.1)
    k = torch.tensor([[-0.5, 0.0, -1.0, 0.0], [0.0, -0.5, 0.0, -1.0]], dtype=torch.float64)
    policy = torch.nn.Linear(4, 2, bias=False).double()  # u = K x, inside the action box here
    policy.weight.data = k.clone()
    p = torch.diag(torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64))
    x = torch.tensor([0.5, -0.2, 0.3, 0.1], dtype=torch.float64)
    w = torch.tensor([0.1, -0.1, 0.1, 0.1], dtype=torch.float64)
    check = LevelCheck(1.0, "refuted", 1, 0.0, x, w, "from the goal", 0.0)
    u = k @ x
    x_next = torch.stack([x[0] + x[2], x[1] + x[3], 0.8 * x[2] + u[0], 0.8 * x[3] + u[1]]) + w
    expected = float(x_next @ p @ x_next)
    got = certified_module._successor_value(system, QuadraticValue(p).double(), policy, check)
    assert got == pytest.approx(expected, rel=1e-12)


def test_the_clause_its_weight_and_the_split_are_what_the_loop_trains_and_verifies(tmp_path, monkeypatch):
    seen = {"fit": [], "verify": []}
    fake = _fake_verifier(["refuted"], [])

    def verify(*args, **kwargs):
        seen["verify"].append((kwargs.get("goal_terminal"), kwargs.get("margin_weight"), kwargs.get("split")))
        return fake(*args, **kwargs)

    real_fit = certified_module.fit_certified

    def fit(*args, **kwargs):
        seen["fit"].append((kwargs.get("goal_terminal"), kwargs.get("condition_weight")))
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(certified_module, "verify_level", verify)
    monkeypatch.setattr(certified_module, "fit_certified", fit)
    cfg = _quick(iterations=1, verify_every=1, goal_terminal=True, condition_weight=0.25, verify_split="adaptive")
    train(cfg, logdir=tmp_path)
    assert seen["fit"] and set(seen["fit"]) == {(True, 0.25)}  # every certified fit
    assert seen["verify"] == [(True, 0.25, "adaptive")]


def test_an_unsettled_verification_adds_its_open_states_to_the_buffer(tmp_path, monkeypatch):
    from torchrl_salved.certify.exact import LevelCheck

    open_states = torch.full((5, 4), 0.5, dtype=torch.float64)

    def verify(system, value, policy, rho, **kwargs):
        return LevelCheck(rho, "unknown", 64, 0.0, open_states=open_states, open_disturbances=torch.zeros(5, 4))

    monkeypatch.setattr(certified_module, "verify_level", verify)
    added = []
    real_add = certified_module.CounterexampleBuffer.add

    def add(self, x, w):
        added.append(x.shape[0])
        return real_add(self, x, w)

    monkeypatch.setattr(certified_module.CounterexampleBuffer, "add", add)
    for verify_open, expected in ((0, []), (3, [3])):
        added.clear()
        trainer_cfg = _quick(iterations=1, verify_every=1, verify_open=verify_open)
        result = train(trainer_cfg, logdir=tmp_path / str(verify_open))
        assert result.metrics[0]["certified_verified"] == -1.0
        assert [n for n in added if n in (3, 5)] == expected  # the fits add their own (larger) batches

"""``salved-certify RUN --exact`` and ``load_certified`` on tiny trained runs."""

import json
import math
from dataclasses import replace

import pytest
import torch

from torchrl_salved.certify import load_certified
from torchrl_salved.certify.cli import main
from torchrl_salved.certify.exact_run import TUBE_WITNESS_FILE, WITNESS_FILE
from torchrl_salved.config import RunRefused, get_preset

EXACT = ["--exact", "--exact-levels", "2", "--exact-max-boxes", "20000"]
SMALL = ["--samples", "64", "--starts", "1", "--steps", "3", "--grid", "6", "4", "--num-candidates", "8"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from torchrl_salved.train.loop import train

    logdir = tmp_path_factory.mktemp("exact-runs")
    quick = get_preset("quick")
    out = {}
    for method, task in (("salved", "pointbot2"), ("saved", "pointbot2"), ("salved", "pendulum")):
        cfg = replace(
            quick,
            env=replace(quick.env, task=task),
            train=replace(quick.train, method=method, iterations=1, progress=False, figures=False),
        )
        out[(method, task)] = train(cfg, logdir, run_name=f"{method}-{task}").run_dir
    return out


def _section(run):
    return json.loads((run / "certificate.json").read_text())["exact"]


def test_exact_section_figure_and_load_certified(runs, capsys):
    run = runs[("salved", "pointbot2")]
    assert main([str(run), *SMALL, *EXACT]) == 0
    out = capsys.readouterr().out
    assert "exact (w_bar 0.15, witness checkpoint)" in out
    section = _section(run)
    for key in (
        "proven",
        "level",
        "volume_fraction",
        "starts_inside",
        "num_starts",
        "disturbance",
        "condition",
        "seconds",
    ):
        assert key in section
    assert section["disturbance"] == [0.15] * 4 and section["witness"] == "checkpoint"
    assert section["num_starts"] == 1 + 10  # the nominal start and the quick preset's 10 demos
    assert len(section["checks"]) <= 2 and all(
        c["status"] in ("proven", "refuted", "unknown") for c in section["checks"]
    )
    for check in section["checks"]:
        if check["status"] == "refuted":  # a refutation names a state of the box
            x = torch.tensor(check["counterexample"])
            assert bool(
                ((x >= torch.tensor(section["box"]["low"])) & (x <= torch.tensor(section["box"]["high"]))).all()
            )
    cert = load_certified(run)
    assert cert.task == "pointbot2" and (math.isnan(cert.level) == (not section["proven"]))
    obs = torch.zeros(3, 5, 4)
    assert cert.value(obs).shape == (3, 5) and cert.witness(obs).shape == (3, 5, 2)
    assert float(cert.value(torch.zeros(1, 4))[0]) == 0.0  # V(goal) = 0
    if section["proven"]:
        assert cert.recheck(20_000) == 0
    pytest.importorskip("matplotlib")
    assert (run / "certificate.png").stat().st_size > 0


def test_the_model_certificate_is_reported_beside_the_exact_one(runs, capsys):
    run = runs[("salved", "pointbot2")]
    argv = [str(run), *SMALL, *EXACT, "--exact-model", "--model-mode", "mean", "--model-beta", "1"]
    assert main(argv) == 0
    assert "on the model (mean, beta 1, witness checkpoint)" in capsys.readouterr().out
    report = json.loads((run / "certificate.json").read_text())
    model = report["exact_model"]
    assert model["mode"] == "mean" and model["beta"] == 1.0 and "exact" in report
    assert "a statement about the model, not the task" in model["assumptions"][0]
    assert main([str(runs[("salved", "pendulum")]), "--exact", "--exact-model"]) == 2
    assert "--exact-model supports the Pointbot tasks only" in capsys.readouterr().err


def test_the_tube_certificate_of_a_run_and_its_counterexample_are_real(runs, capsys):
    from torchrl_salved.certify import load_run_models
    from torchrl_salved.certify.exact_run import run_witness

    run = runs[("salved", "pointbot2")]
    tube = ["--tube", "--tube-max-boxes", "5000", "--tube-steps", "60", "--disturbance", "0", "--goal-terminal"]
    assert main([str(run), *SMALL, *tube, "--margin-weight", "0.25"]) == 0
    assert "tube (w_bar 0, affine, witness checkpoint)" in capsys.readouterr().out
    section = json.loads((run / "certificate.json").read_text())["tube"]
    assert section["num_starts"] == 11 and section["sets"] == "affine" and section["margin_weight"] == 0.25
    assert section["recurrence_decrease"] is True and section["image_slack"] is None
    assert section["start"]["status"] in ("proven", "refuted", "unknown"), section["start"]["status"]
    assert any("union of boxes" in a for a in section["assumptions"])
    assert section["starts_inside"] == (11 if section["start"]["status"] == "proven" else 0)
    if section["start"]["status"] == "refuted":  # a real trajectory: replay it from its start
        models = load_run_models(run)
        policy, value = run_witness(models)[0].double(), models.value.double()

        def step(x):
            return torch.cat([x[:2] + x[2:], 0.8 * x[2:] + policy(x[None])[0].clamp(-1, 1)])

        x = torch.tensor(section["start"]["start"], dtype=torch.float64)
        with torch.no_grad():
            for _ in range(section["start"]["steps"]):
                x = step(x)
            assert torch.allclose(x, torch.tensor(section["start"]["state"], dtype=torch.float64), atol=1e-9)
            if "decrease fails" in section["start"]["reason"]:  # (measured: the nominal start, at step 0)
                nxt = step(x)
                v_next = 0.0 if float(nxt.norm()) <= 1 else float(value(nxt[None]).reshape(()))
                assert v_next - float(value(x[None]).reshape(())) + 0.25 > 0
    reach = ["--no-recurrence-decrease", "--tube-image-slack", "0.02", "--no-figure"]
    assert main([str(run), *SMALL, *tube, *reach]) == 0
    section = json.loads((run / "certificate.json").read_text())["tube"]
    assert section["recurrence_decrease"] is False and section["image_slack"] == 0.02
    assert section["refit"] is None  # not asked
    refuted = section["start"]["status"] == "refuted"
    assert main([str(run), *SMALL, *tube, *reach, "--tube-refit-steps", "40"]) == 0
    section = json.loads((run / "certificate.json").read_text())["tube"]
    refit = section["refit"]
    assert (refit is not None) == refuted  # a refit only where the start tube is refuted
    if refit is not None:
        assert len(refit["checks"]) == refit["steps"] // 25 + (refit["steps"] % 25 > 0)
        assert refit["proven"] == (section["witness"] == "checkpoint, refit on its closed loop")
        assert refit["proven"] == (run / TUBE_WITNESS_FILE).is_file()
        assert refit["proven"] == (section["start"]["status"] == "proven")
    with pytest.raises(SystemExit) as stop:
        main([str(run), "--tube", "--tube-refit-steps", "-1"])
    assert stop.value.code == 2 and "--tube-refit-steps must be >= 0" in capsys.readouterr().err
    pendulum = runs[("salved", "pendulum")]  # the goal box of (theta, theta_dot), the demos' starts
    assert main([str(pendulum), *SMALL, "--tube", "--tube-max-boxes", "5000", "--no-figure"]) == 0
    section = json.loads((pendulum / "certificate.json").read_text())["tube"]
    assert section["num_starts"] == 10 and section["start"]["status"] in ("proven", "refuted", "unknown")
    if section["start"]["status"] == "refuted":  # a real state of a real trajectory
        assert len(section["start"]["start"]) == 2 and len(section["start"]["state"]) == 2
    with pytest.raises(SystemExit) as stop:
        main([str(run), "--tube", "--tube-sets", "polytope"])
    assert stop.value.code == 2 and "--tube-sets" in capsys.readouterr().err


def test_the_tube_falsifier_of_a_run_reports_a_replayable_trajectory(runs, capsys):
    from torchrl_salved.certify import load_run_models
    from torchrl_salved.certify.exact_run import run_witness

    run = runs[("salved", "pointbot2")]
    tube = ["--tube", "--tube-max-boxes", "2000", "--tube-steps", "60", "--goal-terminal", "--no-figure"]
    assert main([str(run), *SMALL, *tube, "--disturbance", "0.3", "--tube-falsify", "16"]) == 0
    assert "goal hold: from the goal's centre the witness" in capsys.readouterr().out
    section = json.loads((run / "certificate.json").read_text())["tube"]
    assert section["falsify"] == 16 and section["disturbance"] == [0.3] * 4
    start = section["start"]
    assert start["by"] == "simulation"  # (measured: w_bar 0.3 breaks the tiny run's tube at once)
    # a real trajectory under the reported disturbances: replayed
    assert start["status"] == "refuted" and start["boxes"] == 0
    models = load_run_models(run)
    policy = run_witness(models)[0].double()
    w = torch.tensor(start["disturbances"], dtype=torch.float64)
    assert w.shape == (start["steps"] + 1, 4) and float(w.abs().max()) <= 0.3
    x = torch.tensor(start["start"], dtype=torch.float64)
    with torch.no_grad():
        for w_t in w[:-1]:
            x = torch.cat([x[:2] + x[2:], 0.8 * x[2:] + policy(x[None])[0].clamp(-1, 1)]) + w_t
    assert torch.allclose(x, torch.tensor(start["state"], dtype=torch.float64), atol=1e-9)
    # the goal hold: where its held push refutes the recurrence, the excursion replays outside G
    hold = section["goal_hold"]
    assert hold["w_hold"] >= 0 and len(hold["equilibrium"]) == 4 and len(hold["corner"]) == 4
    if hold["check"] is not None:
        w = torch.tensor(hold["check"]["disturbance"], dtype=torch.float64)
        assert torch.allclose(w.abs(), torch.full((4,), 0.3, dtype=torch.float64))
        x = torch.tensor(hold["check"]["start"], dtype=torch.float64)
        assert float(x.norm()) <= 1
        with torch.no_grad():
            for _ in range(hold["check"]["steps"]):
                x = torch.cat([x[:2] + x[2:], 0.8 * x[2:] + policy(x[None])[0].clamp(-1, 1)]) + w
                assert float(x.norm()) > 1
        assert torch.allclose(x, torch.tensor(hold["check"]["state"], dtype=torch.float64), atol=1e-9)
    with pytest.raises(SystemExit) as stop:
        main([str(run), "--tube", "--tube-falsify", "-1"])
    assert stop.value.code == 2 and "--tube-falsify must be >= 0" in capsys.readouterr().err


def test_a_run_without_a_witness_gets_one_distilled_and_saved(runs, capsys):
    run = runs[("saved", "pointbot2")]  # SAVED fits no witness in the loop
    assert main([str(run), *SMALL, *EXACT, "--disturbance", "0"]) == 0
    section = _section(run)
    assert section["witness"] == "distilled at certification" and section["disturbance"] == [0.0] * 4
    assert (run / WITNESS_FILE).is_file()
    cert = load_certified(run)
    a = cert.witness(torch.randn(16, 4) * 10)
    assert a.shape == (16, 2) and bool((a.abs() <= 1).all())
    first = cert.witness(torch.ones(2, 4))
    assert main([str(run), *SMALL, *EXACT, "--disturbance", "0"]) == 0  # the same witness again: same seed
    assert torch.equal(load_certified(run).witness(torch.ones(2, 4)), first)


def test_pendulum_gets_the_exact_and_the_sampled_certificate_on_one_box(runs, capsys):
    run = runs[("salved", "pendulum")]
    assert main([str(run), *SMALL, *EXACT]) == 0
    report = json.loads((run / "certificate.json").read_text())
    section = report["exact"]
    assert section["coordinates"] == "(theta, theta_dot)" and section["disturbance"] == [0.0, 0.0]
    low, high = section["box"]["low"], section["box"]["high"]
    assert -math.pi <= low[0] < high[0] <= math.pi and -8 <= low[1] < high[1] <= 8
    assert load_certified(run).coordinates == "(theta, theta_dot)"
    # the sampled certificate: the same box of (theta, theta_dot), on the true dynamics (oracle_env)
    region = report["region"]
    assert region["coordinates"] == "(theta, theta_dot)"
    assert region["low"] == pytest.approx(low, abs=1e-6) and region["high"] == pytest.approx(high, abs=1e-6)
    assert report["options"]["dynamics"] == "task" and report["notes"] == []
    assert 0 < report["certificate"]["num_samples"] <= 64
    failures = torch.load(run / "certificate_failures.pt")["failing_states"]
    assert failures.shape[1] == 3 and torch.allclose(failures[:, :2].pow(2).sum(-1), torch.ones(len(failures)))
    capsys.readouterr()
    assert main([str(run), *SMALL]) == 0  # without --exact too
    assert "on the learned model" not in capsys.readouterr().out


def test_load_certified_refuses_a_folder_without_an_exact_section(tmp_path):
    with pytest.raises(RunRefused, match="no certificate.json with an exact section"):
        load_certified(tmp_path)


def test_certified_recheck_finds_no_failure_on_a_proven_level_and_some_past_it():
    # Certified on a known answer: the quadratic V of an LQR gain (tests/certify/test_exact.py)
    from torchrl_salved.certify import Certified, LinearFeedback, QuadraticValue, discrete_lyapunov, saturation_level
    from torchrl_salved.certify.exact import verify_level
    from torchrl_salved.certify.systems import pointbot_system

    a = torch.tensor([[1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 0.8, 0], [0, 0, 0, 0.8]], dtype=torch.float64)
    b = torch.tensor([[0, 0], [0, 0], [1, 0], [0, 1]], dtype=torch.float64)
    k = torch.tensor([[-0.1155, 0.0, -0.3816, 0.0], [0.0, -0.1155, 0.0, -0.3816]], dtype=torch.float64)
    p = discrete_lyapunov(a + b @ k, 2 * torch.eye(4))
    policy = LinearFeedback(k.float())
    policy.gain = k
    system = pointbot_system(1, -torch.tensor([12.0, 12, 6, 6]), torch.tensor([12.0, 12, 6, 6]), disturbance=0.0)
    level = 0.5 * saturation_level(p, k)
    assert verify_level(system, QuadraticValue(p), policy, level).status == "proven"

    def certified(rho):
        return Certified(
            "pointbot1",
            rho,
            system.low,
            system.high,
            system.disturbance,
            1.0,
            1.0,
            "observation",
            system,
            QuadraticValue(p),
            policy,
        )

    assert certified(level).recheck(50_000) == 0
    assert certified(4 * level).recheck(50_000) > 0  # past saturation the decrease fails somewhere
    assert certified(level).value(torch.zeros(2, 3, 4)).shape == (2, 3)


def test_the_tube_towards_a_terminal_set_of_a_run(runs, capsys):
    from torchrl_salved.certify.terminal import TerminalSet

    run = runs[("salved", "pointbot2")]
    tube = ["--tube", "--tube-max-boxes", "2000", "--tube-steps", "60", "--goal-terminal", "--no-figure"]
    args = [str(run), *SMALL, *tube, "--disturbance", "0.15", "--tube-falsify", "8", "--pad", "1.0"]
    assert main([*args, "--tube-terminal", "--no-tube-past-saturation"]) == 0  # E in K's linear region
    assert "terminal set E (semi-axes" in capsys.readouterr().out
    part = json.loads((run / "certificate.json").read_text())["tube"]["terminal"]
    e = part["terminal_set"]
    assert e["proven"] and e["invariant"] == "proven" and e["safe"] == "proven" and e["by"] == "closed form"
    assert part["start"]["status"] in ("proven", "refuted", "unknown") and "ultimate" in part["statement"]
    # the closed form's terms, recomputed from what the report holds: sqrt(c) (1 - lambda) >= omega
    p, gain = torch.tensor(e["p"], dtype=torch.float64), torch.tensor(e["gain"], dtype=torch.float64)
    assert math.sqrt(e["level"]) * (1 - e["contraction"]) >= e["push"]
    assert (
        e["level"]
        <= e["saturation_level"]
        == pytest.approx(float(1 / (gain @ torch.linalg.inv(p) @ gain.T).diagonal().max()))
    )
    terminal = TerminalSet(
        p, torch.tensor(e["centre"]).double(), e["level"], gain, torch.full((4,), 0.15), 0, 0, 0, "", "", ""
    )
    gen = torch.Generator().manual_seed(0)  # brute force: random states of E, random corners of w
    x = torch.randn(4096, 4, dtype=torch.float64, generator=gen)
    x = (
        x
        * torch.sqrt(e["level"] / terminal.values(x))[:, None]
        * torch.rand(4096, 1, dtype=torch.float64, generator=gen)
    )
    w = torch.where(torch.rand(4096, 4, generator=gen) < 0.5, -0.15, 0.15).double()
    u = (x @ gain.T).clamp(-1, 1)
    nxt = torch.cat([x[:, :2] + x[:, 2:], 0.8 * x[:, 2:] + u], -1) + w
    assert bool(terminal.contains(nxt).all())
    assert main(args) == 0  # without the flag: no terminal part
    assert "terminal" not in json.loads((run / "certificate.json").read_text())["tube"]


def test_the_terminal_set_past_saturation_of_a_run(runs, capsys):
    from torchrl_salved.certify.terminal import TerminalSet

    run = runs[("salved", "pointbot2")]
    tube = ["--tube", "--tube-max-boxes", "2000", "--tube-steps", "60", "--goal-terminal", "--no-figure"]
    args = [str(run), *SMALL, *tube, "--disturbance", "0.05", "--tube-falsify", "8", "--pad", "1.0", "--tube-terminal"]
    assert main([*args, "--no-tube-goal", "--no-tube-past-saturation"]) == 0
    inside = json.loads((run / "certificate.json").read_text())["tube"]["terminal"]
    assert inside["past_saturation"] is False and inside["terminal_set"]["auxiliary"] == 1.0
    assert main([*args, "--no-tube-goal"]) == 0  # the default: E past saturation
    assert "past saturation: auxiliary gain" in capsys.readouterr().out
    part = json.loads((run / "certificate.json").read_text())["tube"]["terminal"]
    e = part["terminal_set"]
    assert part["past_saturation"] is True and e["proven"] and e["by"] == "closed form" and e["auxiliary"] < 1
    assert "entry" in e["design"] and any("Hu and Lin" in a for a in part["assumptions"])
    terminal = TerminalSet.from_report(e)
    # the closed form recomputed from the report: every vertex matrix A + B (D K + (I - D) alpha K) contracts
    a = torch.tensor([[1.0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 0.8, 0], [0, 0, 0, 0.8]], dtype=torch.float64)
    b = torch.cat([torch.zeros(2, 2), torch.eye(2)]).double()
    c = torch.linalg.cholesky(terminal.p).T
    for dv in ((0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)):
        scale = torch.tensor(dv, dtype=torch.float64) * (1 - e["auxiliary"]) + e["auxiliary"]
        vertex = a + b @ (scale[:, None] * terminal.gain)
        assert float(torch.linalg.matrix_norm(c @ vertex @ torch.linalg.inv(c), 2)) <= e["contraction"] + 1e-12
    assert math.sqrt(e["level"]) * (1 - e["contraction"]) >= e["push"]
    # brute force: random states of E (the gain clips on part of it), random corners of w
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(8192, 4, dtype=torch.float64, generator=gen)
    x = (
        x
        * torch.sqrt(e["level"] / terminal.values(x))[:, None]
        * torch.rand(8192, 1, dtype=torch.float64, generator=gen) ** 0.25
    )
    w = torch.where(torch.rand(8192, 4, generator=gen) < 0.5, -0.05, 0.05).double()
    u = x @ terminal.gain.T
    nxt = torch.cat([x[:, :2] + x[:, 2:], 0.8 * x[:, 2:] + u.clamp(-1, 1)], -1) + w
    assert bool(terminal.contains(nxt).all()) and float(u.abs().max()) > 1


def test_the_tube_from_one_start_without_the_decrease(runs, capsys):
    run = runs[("salved", "pointbot2")]
    tube = ["--tube", "--tube-max-boxes", "3000", "--tube-steps", "60", "--goal-terminal", "--no-figure"]
    tube += ["--disturbance", "0", "--tube-falsify", "8", "--margin-weight", "0.25"]
    assert main([str(run), *SMALL, *tube]) == 0
    every = json.loads((run / "certificate.json").read_text())["tube"]
    assert every["starts"][:2] == ["nominal start", "demo 0"] and len(every["start_states"]) == 11
    assert every["decrease"] is True and every["max_frontier"] == 16_384  # the defaults
    one = ["--tube-start", "1", "--tube-sets", "zonotope", "--tube-max-frontier", "4", "--pad", "1.0"]
    assert main([str(run), *SMALL, *tube, *one]) == 0
    asked = json.loads((run / "certificate.json").read_text())["tube"]["start"]
    assert "decrease fails" in asked["reason"] and asked["steps"] == 0  # (measured: V rises on the first step)
    capsys.readouterr()
    assert main([str(run), *SMALL, *tube, *one, "--no-tube-decrease", "--tube-terminal"]) == 0
    out = capsys.readouterr().out
    section = json.loads((run / "certificate.json").read_text())["tube"]
    assert section["starts"] == ["demo 0"] and section["num_starts"] == 1
    assert section["start_states"] == [every["start_states"][1]]  # the first demo's first state, alone
    assert section["decrease"] is False and section["max_frontier"] == 4 and section["sets"] == "zonotope"
    assert "nothing said of V" in section["statement"] and "from demo 0" in section["statement"]
    assert "no decrease asked: reach and safety only" in section["assumptions"]
    towards_e = section["terminal"]["assumptions"]  # said of E, the tube's goal there, not of G
    assert any(a.startswith("E is the target") for a in towards_e) and not any(
        "G is the target" in a for a in towards_e
    )
    assert any(a.startswith("after E is entered, E's gain keeps") for a in towards_e)
    for check in (section["start"], section["terminal"]["start"]):  # neither the falsifier nor the bounds ask V
        assert "decrease fails" not in (check["reason"] or ""), check["reason"]
        assert max(check["frontier"], default=0) <= 4, check["frontier"]
    assert section["terminal"]["decrease"] is False and "nothing said of V" in section["terminal"]["statement"]
    assert "demo 0" in out and ("V not asked" in out or "demo 0 " in out)
    assert main([str(run), *SMALL, *tube, *one, "--no-tube-decrease", "--tube-terminal", "--no-tube-goal"]) == 0
    assert "towards the goal not asked (--no-tube-goal)" in capsys.readouterr().out
    alone = json.loads((run / "certificate.json").read_text())["tube"]
    assert alone["goal"] is False and alone["start"] is None and alone["goal_hold"] is None and alone["boxes"] == 0
    assert alone["terminal"]["start"] == section["terminal"]["start"]  # the same tube towards E, without G's first
    with pytest.raises(SystemExit) as stop:
        main([str(run), "--tube", "--no-tube-goal"])
    assert stop.value.code == 2 and "--tube-goal false (--no-tube-goal) leaves nothing" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main([str(run), "--tube", "--tube-start", "-1"])
    assert stop.value.code == 2 and "--tube-start must be >= 0" in capsys.readouterr().err
    assert main([str(run), "--tube", "--tube-start", "11"]) == 2  # 11 starts: 0..10, refused before any work
    err = capsys.readouterr().err
    assert "--tube-start must be an int in [0, 10] (0 the nominal start, 1..10 the demos' first states)" in err
    with pytest.raises(SystemExit) as stop:
        main([str(run), "--tube", "--tube-max-frontier", "0"])
    assert stop.value.code == 2 and "--tube-max-frontier must be >= 1" in capsys.readouterr().err


def test_the_terminal_line_says_whether_v_was_asked():
    from torchrl_salved.certify.cli import _terminal_line

    e = {"radii": [4.6, 27.1], "design": {"cost": 300}, "invariant": "proven", "by": "closed form", "safe": "proven"}
    part = {"terminal_set": e, "start": {"status": "proven", "steps": 24}}
    asked = _terminal_line(part, 1, ["nominal start"], 0.25)
    assert asked.endswith("; nominal start reaches E within 24 steps, V falling by 0.25 per step")
    assert _terminal_line(part, 11, None).endswith("; all 11 starts reach E within 24 steps (V not asked)")

"""The sampled Lyapunov certificate against closed-form answers, and ``salved-certify`` on tiny runs.

Known answers: on the noise-free Pointbot dynamics ``x' = A x + B u`` with a linear feedback
``u = K x`` that never clips in the region, the closed loop is ``x' = A_cl x``,
``A_cl = A + B K``. With ``P`` solving ``A_cl^T P A_cl - lambda P = -I``, ``V(x) = x^T P x``
gives ``V(x') - lambda V(x) = -||x||^2`` exactly, so with the cost margin ``w 1[||x|| > 1]`` the
condition fails exactly on the shell ``1 < ||x|| < sqrt(w)`` and the verified level is
``c* = lambda_min(P)`` (the smallest ``V`` just outside the unit ball).
"""

import csv
import json
import math
import os
from dataclasses import fields, replace

import pytest
import torch

from torchrl_salved.certify import (
    LinearFeedback,
    certificate_from_step,
    certify,
    certify_values,
    closed_loop_check,
    closed_loop_step,
    decrease_margin,
    format_table,
    load_run_models,
    region_from_states,
    sample_states,
    sampled_bound,
    verified_level,
)
from torchrl_salved.certify.cli import main
from torchrl_salved.envs import PointBotEnv
from torchrl_salved.models import EnsembleModelEnv, ProbabilisticEnsemble

A = torch.tensor([[1.0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 0.8, 0], [0, 0, 0, 0.8]], dtype=torch.float64)
B = torch.tensor([[0.0, 0], [0, 0], [1, 0], [0, 1]], dtype=torch.float64)
K = torch.tensor([[-0.1, 0, -0.5, 0], [0, -0.1, 0, -0.5]], dtype=torch.float64)
"""Per axis ``[[1, 1], [-0.1, 0.3]]``: eigenvalues 0.8 and 0.5; ``|K x| <= 0.6 max|x_i|``."""
A_CL = A + B @ K
BOX = torch.tensor([[-1.5] * 4, [1.5] * 4])
"""``|u| <= 0.9`` inside: no clipping."""
BOX_VOLUME = 3.0**4


def lyapunov_matrix(lam: float) -> torch.Tensor:
    """``P`` with ``A_cl^T P A_cl - lam P = -I`` (Kronecker form)."""
    eye = torch.eye(4, dtype=torch.float64)
    kron = torch.kron(A_CL.T, A_CL.T)
    p = torch.linalg.solve(lam * torch.eye(16, dtype=torch.float64) - kron, eye.reshape(-1)).reshape(4, 4)
    return 0.5 * (p + p.T)


def quadratic(p: torch.Tensor):
    p = p.float()
    return lambda s: ((s @ p) * s).sum(-1, keepdim=True)


def ball_volume_4d(radius: float) -> float:
    return math.pi**2 / 2 * radius**4


def linear_env():
    return PointBotEnv(1, noise_scale=0.0)


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


# -- closed form ---------------------------------------------------------------------------
@pytest.mark.parametrize("lam", [1.0, 0.9])
def test_quadratic_lyapunov_fails_exactly_on_the_shell(lam):
    p = lyapunov_matrix(lam)
    assert torch.allclose(A_CL.T @ p @ A_CL - lam * p, -torch.eye(4, dtype=torch.float64), atol=1e-10)
    w, n = 2.0, 20_000
    cert = certify(
        quadratic(p),
        LinearFeedback(K.float()),
        linear_env(),
        region=BOX,
        num_samples=n,
        lam=lam,
        margin="cost",
        margin_weight=w,
        generator=gen(0),
    )
    assert cert.num_samples == n  # layout 1 has no obstacle to exclude
    assert (cert.states @ K.float().T).abs().max() < 1.0  # no clipping: the closed form applies
    # failures: exactly the shell 1 < ||x|| < sqrt(w), minus nothing else
    radius = cert.states.norm(dim=-1)
    shell = (radius > 1) & (radius**2 < w)
    assert torch.equal(cert.decrease > 0, shell)
    r_fail = cert.failing_states.norm(dim=-1)
    assert r_fail.min() > 1.0 and r_fail.max() < math.sqrt(w) + 1e-5
    # fraction and exempt count: volumes of the shell and of the unit ball in the 3^4 box
    shell_frac = (ball_volume_4d(math.sqrt(w)) - ball_volume_4d(1.0)) / BOX_VOLUME
    sigma = math.sqrt(shell_frac * (1 - shell_frac) / n)
    assert abs(cert.fraction - (1 - shell_frac)) < 4 * sigma
    ball_frac = ball_volume_4d(1.0) / BOX_VOLUME
    assert abs(cert.num_exempt / n - ball_frac) < 4 * math.sqrt(ball_frac / n)
    # c*: the smallest V on the failing shell is lambda_min(P) (at ||x|| -> 1 along its eigenvector)
    lam_min = float(torch.linalg.eigvalsh(p)[0])
    assert lam_min * (1 - 1e-6) <= cert.c_star <= 1.15 * lam_min
    # {V <= c*} is an ellipsoid inside the box: volume (pi^2 / 2) c*^2 / sqrt(det P)
    ell_frac = math.pi**2 / 2 * cert.c_star**2 / math.sqrt(float(torch.linalg.det(p))) / BOX_VOLUME
    assert abs(cert.level_fraction - ell_frac) < 4 * math.sqrt(ell_frac / n) + 1e-4
    # the bound on the fresh sample of n states, with whatever failures it found below c*
    assert cert.selection_samples == cert.validation_samples == n
    assert cert.failures_in_level <= 0.002 * n
    assert cert.bound == pytest.approx(sampled_bound(n, 0.05, cert.failures_in_level))


def test_verified_level_is_exact_along_the_slowest_direction():
    """States ``r v_min`` on a grid of ``r``: the first failure is the first ``r > 1``."""
    p = lyapunov_matrix(1.0)
    evals, evecs = torch.linalg.eigh(p)
    r = torch.linspace(0.0, 1.5, 151, dtype=torch.float64)  # step 0.01
    states = (r[:, None] * evecs[:, 0]).float()
    cert = certify(quadratic(p), LinearFeedback(K.float()), linear_env(), states=states, margin_weight=2.0)
    first = int(torch.nonzero(r > 1.0 + 1e-9)[0])  # r = 1.01
    v_first = float(quadratic(p)(states[first : first + 1]))
    assert v_first == pytest.approx(float(evals[0]) * float(r[first]) ** 2, rel=1e-5)
    assert cert.c_star == float(torch.nextafter(torch.tensor(v_first), torch.tensor(-math.inf)))
    assert cert.num_failures == int(((r > 1.0 + 1e-9) & (r**2 < 2.0)).sum())


def test_a_bump_in_v_is_found_where_the_algebra_puts_it():
    """``V = x^T P x + h 1[x > 1]``: the step fails exactly where it enters ``x > 1`` from
    outside (``x <= 1 < x + vx``), except inside the goal, which is exempt."""
    p = lyapunov_matrix(1.0)
    base = quadratic(p)
    h = 100.0  # larger than any ||x||^2 in the box

    def bumped(s):
        return base(s) + h * (s[..., :1] > 1.0).float()

    cert = certify(
        bumped, LinearFeedback(K.float()), linear_env(), region=BOX, num_samples=4000, margin="none", generator=gen(1)
    )
    x, vx = cert.states[:, 0], cert.states[:, 2]
    enters = (x <= 1.0) & (x + vx > 1.0)
    in_goal = cert.states.norm(dim=-1) <= 1.0
    assert torch.equal(cert.decrease > 0, enters)
    expected = enters & ~in_goal
    assert cert.num_failures == int(expected.sum()) > 100
    assert torch.equal(cert.failing_states, cert.states[expected])
    assert (in_goal & enters).any()  # exempt states that do fail the raw condition ...
    assert cert.fraction == pytest.approx(1 - float(enters.float().mean()))  # ... count in the fraction
    assert cert.c_star < float(cert.values[expected].min())
    assert not ((cert.values <= cert.c_star) & expected).any()


def test_given_level_counts_failures_and_widens_the_bound():
    v = lambda s: s.pow(2).sum(-1, keepdim=True)  # noqa: E731
    x = torch.tensor([[2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 0.0]])
    nxt = torch.stack([0.5 * x[0], 1.5 * x[1], 0.5 * x[2], 0.5 * x[3]])  # x[1] grows
    cert = certificate_from_step(v, x, nxt, margin="none")
    assert cert.c_star < 9.0 and cert.num_in_level == 1 and cert.failures_in_level == 0
    cert = certificate_from_step(v, x, nxt, margin="none", level=16.0)
    assert cert.num_in_level == 3 and cert.failures_in_level == 1
    assert cert.bound == pytest.approx(sampled_bound(4, 0.05, failures=1))


def test_a_level_picked_on_a_lucky_sample_is_caught_by_the_fresh_one():
    """``V = ||x||^2`` decreases everywhere except on a band ``2 < x_0 < 2.5`` where ``x' = 2x``.
    A selection sample that misses the band verifies a level far above it; the independent
    validation sample lands in the band below that level, counts its failures and widens the
    bound, where the same-sample count would have claimed none."""
    v = lambda s: s.pow(2).sum(-1, keepdim=True)  # noqa: E731

    def step(x):
        band = (x[:, 0] > 2.0) & (x[:, 0] < 2.5)
        return torch.where(band[:, None], 2.0 * x, 0.5 * x).unsqueeze(1)  # [N, 1, 2]

    box = torch.tensor([[-4.0, -4.0], [4.0, 4.0]])
    fresh = sample_states(box, 2000, generator=gen(0))
    lucky = fresh[(fresh[:, 0] < 2.0) | (fresh[:, 0] > 2.5)][:1000]  # happens to miss the band
    fresh = sample_states(box, 1000, generator=gen(1))
    cert = certificate_from_step(v, lucky, step(lucky), margin="none", validation=(fresh, step(fresh)))
    assert cert.num_failures == 0 and cert.c_star == float(v(lucky).max())  # nothing failed on the selection
    band = (fresh[:, 0] > 2.0) & (fresh[:, 0] < 2.5) & (v(fresh)[:, 0] <= cert.c_star)
    assert cert.failures_in_level == int(band.sum()) > 30  # ~1/16 of the box
    assert cert.selection_samples == 1000 and cert.validation_samples == 1000
    assert cert.bound == pytest.approx(sampled_bound(1000, 0.05, cert.failures_in_level))
    assert cert.bound > 0.04 > 10 * sampled_bound(1000, 0.05, 0)  # the same-sample claim, ln(20)/N
    same = certificate_from_step(v, lucky, step(lucky), margin="none")
    assert same.failures_in_level == 0 and math.isnan(same.bound)  # no fresh sample: no bound claimed


def test_certify_values_chooses_on_one_sample_and_bounds_on_another():
    p = lyapunov_matrix(1.0)
    pi = LinearFeedback(K.float())
    cert = certify(
        quadratic(p),
        pi,
        linear_env(),
        region=BOX,
        num_samples=300,
        validation_samples=200,
        margin_weight=2.0,
        generator=gen(3),
    )
    assert cert.selection_samples == cert.num_samples == 300 and cert.validation_samples == 200
    # the selection states are those of a single draw; the validation states come after them
    first = sample_states(BOX, 300, generator=gen(3))
    assert torch.equal(cert.states, first)
    assert cert.bound == pytest.approx(sampled_bound(200, 0.05, cert.failures_in_level))
    d = cert.to_dict()
    assert d["selection_samples"] == 300 and d["validation_samples"] == 200


def test_worst_draw_is_the_largest_successor_value():
    v = lambda s: s.pow(2).sum(-1, keepdim=True)  # noqa: E731
    x = torch.tensor([[2.0, 0.0]])
    nxt = torch.tensor([[[1.0, 0.0], [3.0, 0.0]]])  # V(x') 1 and 9: the mean decreases, the worst does not
    mean, _ = decrease_margin(v, x, nxt, margin="none")
    worst, _ = decrease_margin(v, x, nxt, margin="none", draws="worst")
    assert mean.item() == pytest.approx(5.0 - 4.0) and worst.item() == pytest.approx(9.0 - 4.0)
    with pytest.raises(ValueError, match="draws must be"):
        decrease_margin(v, x, nxt, draws="median")


def test_decrease_margin_averages_the_draws():
    v = lambda s: s.pow(2).sum(-1, keepdim=True)  # noqa: E731
    x = torch.tensor([[2.0, 0.0]])
    nxt = torch.tensor([[[1.0, 0.0], [3.0, 0.0]]])  # E[V(x')] = (1 + 9) / 2
    d, v_x = decrease_margin(v, x, nxt, lam=0.5, margin="cost", margin_weight=2.0)
    assert d.item() == pytest.approx(5.0 - 0.5 * 4.0 + 2.0) and v_x.item() == 4.0
    d, _ = decrease_margin(v, x, nxt, margin=lambda s: s[:, 0], margin_weight=0.5)
    assert d.item() == pytest.approx(5.0 - 4.0 + 1.0)


# -- the bound and the level --------------------------------------------------------------
def test_sampled_bound_formula_and_clopper_pearson():
    assert sampled_bound(1000, 0.05) == pytest.approx(math.log(20) / 1000)
    assert sampled_bound(100, 0.01) == pytest.approx(math.log(100) / 100)
    assert sampled_bound(2, 0.01) == 1.0  # capped
    for n, k, delta in ((100, 1, 0.05), (500, 7, 0.1), (50, 49, 0.05)):
        bound = sampled_bound(n, delta, failures=k)
        cdf = (
            torch.distributions.Binomial(n, torch.tensor(bound, dtype=torch.float64))
            .log_prob(torch.arange(k + 1, dtype=torch.float64))
            .exp()
            .sum()
        )
        assert float(cdf) == pytest.approx(delta, rel=1e-6)  # P(Bin(n, bound) <= k) = delta
    assert sampled_bound(100, 0.05, failures=1) == pytest.approx(0.0466, abs=1e-4)  # tables
    assert sampled_bound(100, 0.05, failures=1) < sampled_bound(100, 0.05, failures=2)
    assert sampled_bound(10, 0.05, failures=10) == 1.0
    with pytest.raises(ValueError, match="delta must be in"):
        sampled_bound(10, 1.5)
    with pytest.raises(ValueError, match="failures must be"):
        sampled_bound(10, 0.05, failures=11)
    with pytest.raises(ValueError, match="num_samples must be"):
        sampled_bound(0, 0.05)


def test_verified_level_matches_sorting():
    g = gen(3)
    values = torch.rand(500, generator=g)
    fails = torch.rand(500, generator=g) < 0.02
    order = torch.argsort(values)
    first = order[fails[order]][0]
    assert verified_level(values, fails) == float(torch.nextafter(values[first], torch.tensor(-math.inf)))
    assert not (fails & (values <= verified_level(values, fails))).any()
    assert verified_level(values, torch.zeros(500, dtype=torch.bool)) == float(values.max())
    nan_fail = torch.tensor([float("nan"), 1.0, 2.0])
    assert verified_level(nan_fail, torch.tensor([True, False, True])) < 2.0  # NaN is in no level set
    with pytest.raises(ValueError, match="must be"):
        verified_level(values, fails[:3])


# -- steps, comparisons, closed loop -------------------------------------------------------
def test_model_env_step_uses_member_p_mod_e():
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, num_members=3, hidden=8, depth=1, weight_decays=(0.0, 0.0))
    env = EnsembleModelEnv(model, PointBotEnv(1), sample=False, seed=0)
    states = torch.randn(5, 4, generator=gen(0))
    pi = LinearFeedback(K.float())
    nxt = closed_loop_step(pi, env, states, num_draws=6)  # [5, 6, 4]
    actions = (states @ K.float().T).clamp(-1.0, 1.0)  # the model env clips to the action bounds
    mean, _ = model.predict(states, actions)  # [E, 5, 4]
    for p in range(6):
        assert torch.allclose(nxt[:, p], states + mean[p % 3], atol=1e-6)


def test_certify_values_shares_samples_and_successors():
    p = lyapunov_matrix(1.0)
    values = {"lyapunov": quadratic(p), "norm": lambda s: s.norm(dim=-1, keepdim=True)}
    pi = LinearFeedback(K.float())
    certs = certify_values(values, pi, linear_env(), region=BOX, num_samples=512, generator=gen(2))
    assert list(certs) == ["lyapunov", "norm"]
    assert certs["lyapunov"].states is certs["norm"].states
    alone = certify(values["norm"], pi, linear_env(), name="norm", region=BOX, num_samples=512, generator=gen(2))
    assert alone.fraction == certs["norm"].fraction and alone.c_star == certs["norm"].c_star
    table = format_table(certs)
    assert "lyapunov" in table and "norm" in table
    with pytest.raises(ValueError, match="lacks"):
        certify_values(values, {"lyapunov": pi}, linear_env(), region=BOX, num_samples=8)


def test_same_seed_same_certificate_and_obstacles_excluded():
    env = PointBotEnv(2, noise_scale=0.05, seed=0)
    box = torch.tensor([[-35.0, -25.0, -1.0, -1.0], [-15.0, 25.0, 1.0, 1.0]])
    v = lambda s: s.pow(2).sum(-1, keepdim=True)  # noqa: E731
    pi = LinearFeedback(torch.zeros(2, 4))
    a = certify(v, pi, env, region=box, num_samples=1000, generator=gen(5))
    env = PointBotEnv(2, noise_scale=0.05, seed=0)
    b = certify(v, pi, env, region=box, num_samples=1000, generator=gen(5))
    assert a.to_dict() == b.to_dict()
    assert not env.in_obstacle(a.states).any()
    wall_frac = (10 * 40) / (20 * 50)  # the wall's share of the (x, y) box
    assert abs(a.num_samples / 1000 - (1 - wall_frac)) < 4 * math.sqrt(wall_frac * (1 - wall_frac) / 1000)


def test_closed_loop_check_stable_and_unstable_feedback():
    p = lyapunov_matrix(1.0)
    starts = sample_states(BOX, 32, generator=gen(4))
    stable = closed_loop_check(quadratic(p), LinearFeedback(K.float()), linear_env(), steps=40, starts=starts)
    assert (stable.observations[:, :-1] @ K.float().T).abs().max() < 1.0  # no clipping: V(x') - V(x) = -||x||^2
    assert stable.monotone_fraction == 1.0 and stable.step_decrease_fraction == 1.0
    assert stable.goal_fraction == 1.0 and stable.success_fraction == 1.0
    # v' = 1.3 v from states moving away from the origin (p . v > 0): ||p|| and ||v|| grow every
    # step, so ||x||^2 increases at every step and the goal is never reached
    outward = LinearFeedback(torch.tensor([[0.0, 0, 0.5, 0], [0, 0.0, 0, 0.5]]))
    away = starts[((starts[:, :2] * starts[:, 2:]).sum(-1) > 0) & (starts.norm(dim=-1) > 1.0)]
    assert away.shape[0] >= 5
    unstable = closed_loop_check(lambda s: s.pow(2).sum(-1, keepdim=True), outward, linear_env(), steps=20, starts=away)
    assert unstable.monotone_fraction == 0.0 and unstable.step_decrease_fraction == 0.0
    assert unstable.goal_fraction == 0.0 and unstable.success_fraction == 0.0
    starts_from_env = closed_loop_check(
        quadratic(p), LinearFeedback(K.float()), PointBotEnv(1, seed=0), num_starts=3, steps=2
    )
    assert starts_from_env.observations.shape == (3, 3, 4)
    assert (starts_from_env.observations[:, 0, 0] < -90).all()  # layout 1 starts near (-100, 0)


def test_bad_input_names_the_argument():
    v = lambda s: s.pow(2).sum(-1, keepdim=True)  # noqa: E731
    pi = LinearFeedback(K.float())
    with pytest.raises(ValueError, match="region must be"):
        sample_states(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), 10)
    with pytest.raises(ValueError, match="num_samples must be"):
        sample_states(BOX, 0)
    with pytest.raises(ValueError, match="margin must be"):
        certify(v, pi, linear_env(), region=BOX, margin="level")
    with pytest.raises(ValueError, match="lam must be"):
        certify(v, pi, linear_env(), region=BOX, lam=-1.0)
    with pytest.raises(ValueError, match="num_draws must be"):
        closed_loop_step(pi, linear_env(), torch.zeros(2, 4), num_draws=0)
    with pytest.raises(ValueError, match="pass a region"):
        certify(v, pi, linear_env())
    with pytest.raises(ValueError, match="states must be"):
        region_from_states(torch.zeros(0, 4))
    with pytest.raises(ValueError, match="tolerance must be"):
        closed_loop_check(v, pi, linear_env(), tolerance=-1.0)
    with pytest.raises(ValueError, match="gain must be"):
        LinearFeedback(torch.zeros(4))


def test_region_from_states_pads_each_side():
    states = torch.tensor([[0.0, 0.0, 0.0, 0.0], [10.0, 20.0, 0.5, 0.0]])
    box = region_from_states(states, pad=0.1, min_pad=1.0)
    assert torch.allclose(box, torch.tensor([[-1.0, -2.0, -1.0, -1.0], [11.0, 22.0, 1.5, 1.0]]))


# -- salved-certify on tiny run folders ----------------------------------------------------
@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    from torchrl_salved.config import get_preset
    from torchrl_salved.train.loop import train

    logdir = tmp_path_factory.mktemp("runs")
    quick = get_preset("quick")
    runs = {}
    for method in ("salved", "saved"):
        cfg = replace(quick, train=replace(quick.train, method=method, iterations=1, progress=False, figures=False))
        runs[method] = train(cfg, logdir, run_name=method).run_dir
    return runs


def test_cli_writes_report_row_figure_and_failures(tiny_runs, capsys):
    run = tiny_runs["salved"]
    argv = [
        str(run),
        str(tiny_runs["saved"]),
        "--samples",
        "200",
        "--starts",
        "2",
        "--steps",
        "4",
        "--grid",
        "8",
        "6",
        "--num-draws",
        "2",
        "--num-candidates",
        "10",
        "--seed",
        "1",
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "salved" in out and "saved" in out and "holds" in out  # both runs, then the side-by-side table
    report = json.loads((run / "certificate.json").read_text())
    cert, loop = report["certificate"], report["closed_loop"]
    assert report["method"] == "salved" and report["iteration"] == 1
    assert report["options"]["num_candidates"] == 10 and report["options"]["num_particles"] == 2
    assert 0 < cert["num_samples"] <= 200  # obstacle states excluded
    assert 0.0 <= cert["fraction"] <= 1.0
    assert report["selection_samples"] == cert["num_samples"] and 0 < report["validation_samples"] <= 200
    assert cert["bound"] == pytest.approx(sampled_bound(report["validation_samples"], 0.05, cert["failures_in_level"]))
    low, high = torch.tensor(report["region"]["low"]), torch.tensor(report["region"]["high"])
    assert (low < high).all()
    assert loop["num_starts"] == 2 and loop["steps"] == 4
    failures = torch.load(run / "certificate_failures.pt")["failing_states"]
    assert failures.shape == (cert["num_failures"], 4)
    assert ((failures >= low) & (failures <= high)).all()
    pytest.importorskip("matplotlib")
    assert report["figure"] == "certificate.png" and (run / "certificate.png").stat().st_size > 0
    # a second call appends a second metrics row
    assert main([str(run), "--samples", "64", "--starts", "1", "--steps", "2", "--no-figure", "--margin", "none"]) == 0
    with (run / "certificate.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and rows[0]["margin"] == "cost" and rows[1]["margin"] == "none"
    assert int(rows[1]["num_samples"]) <= 64


def test_run_models_rebuild_the_trained_value(tiny_runs):
    from torchrl_salved.models import EnsembleValue, LyapunovValue

    salved = load_run_models(tiny_runs["salved"])
    saved = load_run_models(tiny_runs["saved"])
    assert isinstance(salved.value, LyapunovValue) and isinstance(saved.value, EnsembleValue)
    state = torch.load(tiny_runs["salved"] / "checkpoint.pt", weights_only=False)
    assert torch.equal(salved.value.s_v, state["models"]["value"]["s_v"])
    assert salved.transitions.shape[0] == state["buffer"].shape[0]
    assert salved.safe_set.contains(salved.transitions["observation"][:5]).all()
    assert main([str(tiny_runs["salved"]) + "-missing"]) == 2


def test_certify_refuses_a_run_folder_in_use_and_leaves_it_untouched(tiny_runs, capsys):
    from torchrl_salved.run_dir import LOCK, RunFolder

    run = tiny_runs["saved"]
    before = {p.name: p.stat().st_mtime_ns for p in run.iterdir() if p.name != LOCK}
    argv = [str(run), "--samples", "8", "--starts", "1", "--steps", "1", "--no-figure"]
    with RunFolder.acquire(run):  # a training run holds the folder
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"in use by pid {os.getpid()}" in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir() if p.name != LOCK} == before
    assert main(argv) == 0  # released: certify runs, and releases the folder in turn
    with RunFolder.acquire(run):
        pass


def test_cli_refusals_are_one_line(tiny_runs, tmp_path, capsys):
    import subprocess
    import sys

    run = tiny_runs["salved"]
    proc = subprocess.run(
        [sys.executable, "-m", "torchrl_salved.certify", str(run), "--grid", "0", "0"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("salved-certify: error: --grid") and "Traceback" not in proc.stderr
    # a config edited to another width: the weights no longer fit
    edited = tmp_path / "edited"
    edited.mkdir()
    (edited / "checkpoint.pt").write_bytes((run / "checkpoint.pt").read_bytes())
    config = json.loads((run / "config.json").read_text())
    config["value"]["hidden"] *= 2
    (edited / "config.json").write_text(json.dumps(config))
    for argv, needle in (
        ([str(edited)], "do not fit"),
        ([str(run), "--device", "gpu"], "--device"),
        ([str(run), "--pad", "inf"], "pad must be a finite"),
        ([str(run), "--lam", "nan"], "lam"),
        ([str(run), "--threads", "-1"], "--threads"),
    ):
        try:
            code = main([*argv, "--samples", "8", "--starts", "1", "--steps", "1", "--no-figure"])
        except SystemExit as stop:
            code = stop.code
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, (argv, err)


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file() and p.name != "salved-run.lock"}


@pytest.mark.parametrize("second", ["missing", "no value", "l_s of saved", "in use"])
def test_every_folder_is_checked_before_the_first_computation(tiny_runs, tmp_path, capsys, second):
    """``salved-certify A B`` with B refused: A is not certified either (nothing written into it)."""
    import contextlib

    from torchrl_salved.config import get_preset
    from torchrl_salved.run_dir import RunFolder
    from torchrl_salved.train.loop import train

    first, level = tiny_runs["salved"], []
    if second == "missing":
        other = tmp_path / "missing"
    elif second == "no value":
        quick = get_preset("quick")
        cfg = replace(quick, train=replace(quick.train, method="cem", iterations=1, progress=False, figures=False))
        other = train(cfg, tmp_path, run_name="cem").run_dir
    elif second == "l_s of saved":
        other, level = tiny_runs["saved"], ["--level", "l_s"]
    else:
        other = tiny_runs["saved"]
    before = _files(first)
    argv = [str(first), str(other), *level, "--samples", "8", "--starts", "1", "--steps", "1", "--no-figure"]
    with RunFolder.acquire(other) if second == "in use" else contextlib.nullcontext():  # a training run holds it
        assert main(argv) == 2
    err = capsys.readouterr()
    assert len(err.err.strip().splitlines()) == 1 and str(other) in err.err and err.out == ""
    assert _files(first) == before


@pytest.mark.parametrize(
    "argv,line",
    [
        (["--samples", "0"], "salved-certify: error: --samples must be >= 1, got 0"),
        (["--starts", "0"], "salved-certify: error: --starts must be >= 1, got 0"),
        (["--num-candidates", "1"], "salved-certify: error: --num-candidates must be >= 2, got 1"),
        (["--chunk-size", "0"], "salved-certify: error: --chunk-size must be >= 1, got 0"),
        (["--seed", str(2**64)], f"salved-certify: error: --seed must be >= 0 and <= {2**63 - 1}, got {2**64}"),
        (["--seed", "-1"], f"salved-certify: error: --seed must be >= 0 and <= {2**63 - 1}, got -1"),
    ],
)
def test_an_option_refusal_names_its_flag_before_any_folder_is_read(argv, line, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main([str(tmp_path / "no-such-run"), *argv])
    assert stop.value.code == 2 and capsys.readouterr().err.strip().splitlines() == [line]


@pytest.mark.parametrize(
    "old,new", [("--candidates", "--num-candidates"), ("--particles", "--num-particles"), ("--draws", "--num-draws")]
)
def test_old_certify_flags_are_refused_naming_the_new_one(old, new, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["some-run", old, "3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and err == [f"salved-certify: error: {old} was renamed {new}"]


def test_cli_help_lists_every_option_with_its_doc(capsys):
    from torchrl_salved.certify.run import CertifyArgs
    from torchrl_salved.cli_args import field_docs

    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    assert stop.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    docs = field_docs(CertifyArgs)
    assert len(docs) == len(fields(CertifyArgs))
    for name, doc in docs.items():
        assert doc in out, name
    for flag in ("--samples SAMPLES", "--starts STARTS", "--draw-reduction {mean,worst,none}", "--grid NX NY"):
        assert flag in out, flag
    assert "(default: 2048)" in out and "--no-figure" in out


@pytest.mark.parametrize("argv", [["run", "--nope", "1"], ["run", "--num_samples", "3"], ["run", "--grid", "4"]])
def test_cli_unknown_flags_and_bad_values_are_one_error_line(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and err[0].startswith("salved-certify: error: "), err

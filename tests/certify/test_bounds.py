"""Sound bounds (certify.bounds) against brute force: 10^6 random points per case, none outside.

Each case draws 200 random boxes and 5,000 uniform points in each, evaluates the function
exactly (float64) and checks the value, and for scalar outputs the gradient, against the
box's bounds.
"""

import math

import pytest
import torch
from torch import nn

from torchrl_salved.certify.bounds import Bound, affine_forms, bound_module, bound_policy, bound_value, error_symbols
from torchrl_salved.certify.closed_loop import LinearFeedback
from torchrl_salved.models import EnsembleValue, LyapunovValue, WitnessPolicy
from torchrl_salved.models.layers import EnsembleMLP

BOXES, POINTS = 200, 5000  # 10^6 points


def _boxes(n_in, scale, width, seed, points):
    gen = torch.Generator().manual_seed(seed)
    c = torch.randn(BOXES, n_in, generator=gen, dtype=torch.float64) * scale
    r = torch.rand(BOXES, n_in, generator=gen, dtype=torch.float64) * width
    z = (c - r)[:, None] + torch.rand(BOXES, points, n_in, generator=gen, dtype=torch.float64) * (2 * r)[:, None]
    return c - r, c + r, z


def _assert_encloses(bound_fn, exact_fn, n_in, *, scale=3.0, width=1.0, seed=0, points=POINTS, slack=1e-9):
    lo, hi, z = _boxes(n_in, scale, width, seed, points)
    b = bound_fn(Bound.input(lo, hi))
    z.requires_grad_(len(b.shape) == 1)
    y = exact_fn(z.reshape(-1, n_in)).reshape(BOXES, points, *b.shape[1:])
    tol = 1e-9 * (1 + y.abs())
    expand = (slice(None), None)
    assert not bool(((y < b.lo[expand] - tol) | (y > b.hi[expand] + tol)).any()), "a value outside its bounds"
    a_lo, a_hi = b.affine_interval()  # the affine form alone encloses too (lo, hi intersect three forms)
    assert not bool(((y < a_lo[expand] - tol) | (y > a_hi[expand] + tol)).any()), "a value outside the affine form"
    assert bool((b.hi - b.lo).isfinite().all())
    if len(b.shape) == 1:
        (grad,) = torch.autograd.grad(y.sum(), z)
        jlo, jhi = (b.jc - b.jr)[expand], (b.jc + b.jr)[expand]
        gtol = 1e-9 * (1 + grad.abs())
        assert not bool(((grad < jlo - gtol) | (grad > jhi + gtol)).any()), "a gradient outside its bounds"
    # the bounds are not vacuous: within a small factor of the sampled range
    spread = (y.amax(1) - y.amin(1)).mean().detach()
    assert float((b.hi - b.lo).mean()) < 20 * float(spread) + slack


@pytest.mark.parametrize(
    ("activation", "points"),
    [(nn.Tanh, POINTS), (nn.SiLU, POINTS), (nn.ReLU, 500), (nn.Sigmoid, 500), (nn.Softplus, 500)],
)
def test_mlp_bounds_hold_on_random_points(activation, points):
    # 10^6 points for the activations the project's networks use (tanh: the witness; SiLU:
    # the values and the dynamics), 10^5 for the others
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 16), activation(), nn.Linear(16, 16), activation(), nn.Linear(16, 1)).double()
    _assert_encloses(lambda b: bound_module(net, b)[:, 0], lambda z: net(z)[..., 0], 3, points=points)


@pytest.mark.parametrize("activation", [nn.Tanh, nn.SiLU])
def test_error_symbol_bounds_hold_on_random_points(activation, lyapunov64):
    # the symbols' path (error_symbols(True)) against brute force: a net of three hidden layers (the
    # first two activations' errors pass two and three layers as symbols), a Lyapunov value on an
    # EnsembleMLP and a witness; 10^6 points for the net, 10^5 for the others
    torch.manual_seed(4)
    net = nn.Sequential(
        nn.Linear(3, 16),
        activation(),
        nn.Linear(16, 16),
        activation(),
        nn.Linear(16, 16),
        activation(),
        nn.Linear(16, 1),
    ).double()
    value = LyapunovValue(4, hidden=16, depth=3, s_v=0.5).double()
    value.standardizer.fit(torch.randn(100, 4, dtype=torch.float64) * 3)
    pi = WitnessPolicy(4, torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 0.5]), hidden=8).double()
    with error_symbols(True):
        _assert_encloses(lambda b: bound_module(net, b)[:, 0], lambda z: net(z)[..., 0], 3)
        _assert_encloses(lambda b: bound_value(value, b), lambda z: lyapunov64(value, z), 4, points=500)
        _assert_encloses(lambda b: bound_policy(pi, b), lambda z: pi(z), 4, points=500)


def test_lyapunov_value_bounds_hold_on_a_million_points(lyapunov64):
    torch.manual_seed(1)
    value = LyapunovValue(4, hidden=16, depth=2, s_v=0.5).double()
    value.standardizer.fit(torch.randn(100, 4, dtype=torch.float64) * 3)
    _assert_encloses(lambda b: bound_value(value, b), lambda z: lyapunov64(value, z), 4)


@pytest.mark.parametrize(("head", "points"), [("linear", POINTS), ("softplus", 500), ("clamp", 500)])
def test_ensemble_value_bounds_hold_on_random_points(head, points):
    # 10^6 points for SAVED's default head (linear), 10^5 for the others
    torch.manual_seed(2)
    value = EnsembleValue(4, num_members=3, hidden=16, depth=2, head=head).double()
    value.norm.fit(torch.randn(100, 4, dtype=torch.float64) * 2)
    _assert_encloses(lambda b: bound_value(value, b), lambda z: value(z)[..., 0], 4, width=0.5, points=points)


def test_policy_bounds_hold_on_a_million_points():
    torch.manual_seed(3)
    pi = WitnessPolicy(4, torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 0.5]), hidden=8).double()
    _assert_encloses(lambda b: bound_policy(pi, b), lambda z: pi(z), 4)
    gain = LinearFeedback(torch.tensor([[-0.5, 0.0, -1.0, 0.2], [0.1, -0.3, 0.0, -0.9]]))
    _assert_encloses(lambda b: bound_policy(gain, b), lambda z: z @ gain.gain.double().T, 4)


@pytest.mark.parametrize(
    ("name", "bound_fn", "exact_fn"),
    [
        ("sin * y", lambda b: b[:, 0].sin() * b[:, 1], lambda z: torch.sin(z[..., 0]) * z[..., 1]),
        ("cos^2", lambda b: b[:, 0].cos().square(), lambda z: torch.cos(z[..., 0]) ** 2),
        ("clamp * y", lambda b: b[:, 0].clamp(-1, 1) * b[:, 1], lambda z: z[..., 0].clamp(-1, 1) * z[..., 1]),
        ("sqrt(x^2 + 1)", lambda b: (b[:, 0].square() + 1).sqrt(), lambda z: (z[..., 0] ** 2 + 1).sqrt()),
        ("exp(-x^2)", lambda b: (-b[:, 0].square()).exp(), lambda z: torch.exp(-(z[..., 0] ** 2))),
    ],
)
def test_elementary_bounds_hold_on_random_points(name, bound_fn, exact_fn):
    # 10^5 points each: these are the building blocks the network cases above exercise again
    _assert_encloses(bound_fn, exact_fn, 2, scale=3.0, width=2.0, points=500, slack=1.0)


def test_first_order_form_keeps_correlation():
    # V(x+) - V(x) = -0.75 x^2 for V = x^2, x+ = 0.5 x on [1.9, 2.1]: exact range 0.6 wide, plain
    # intervals 1.0 ([0.9025, 1.1025] - [3.61, 4.41]), the first-order form 0.65
    b = Bound.input(torch.tensor([[1.9]]), torch.tensor([[2.1]]))[:, 0]
    d = (b * 0.5).square() - b.square()
    assert float(d.lo) <= -0.75 * 2.1**2 + 1e-12 and float(d.hi) >= -0.75 * 1.9**2 - 1e-12
    assert float(d.hi - d.lo) < 0.66


def test_affine_form_known_answers():
    # V(x+) - V(x) = -0.75 x^2 on [1.9, 2.1]: the affine form 0.6125 wide (0.6 exact, 0.65 without it);
    # x y - x y on [0, 1] x [1, 3]: [-1, 1] (the first-order form [-2, 2]); a linear map is exact
    b = Bound.input(torch.tensor([[1.9]]), torch.tensor([[2.1]]))[:, 0]
    d = (b * 0.5).square() - b.square()
    assert abs(float(d.hi - d.lo) - 0.6125) < 1e-6  # the box ends are float32
    with affine_forms(False):
        old = (b * 0.5).square() - b.square()
    assert abs(float(old.hi - old.lo) - 0.65) < 1e-6
    z = Bound.input(torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 3.0]]))
    xy = z[:, 0] * z[:, 1] - z[:, 0] * z[:, 1]
    assert (float(xy.lo), float(xy.hi)) == (-1.0, 1.0)
    lin = z.linear(torch.tensor([[2.0, -1.0]], dtype=torch.float64))
    assert torch.allclose(torch.stack(lin.affine_interval()).flatten(), torch.tensor([-3.0, 1.0], dtype=torch.float64))
    # sqrt's derivative is unbounded at 0: the slope at the other end is kept; a bound that reaches
    # below 0 (an over-approximated variance) is clamped first, so the form holds on the real inputs
    for low in (0.0, -0.5):
        a = Bound.input(torch.tensor([[low]], dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64))[:, 0]
        s = a.sqrt()
        x = torch.linspace(max(low, 0.0), 1.0, 10_001, dtype=torch.float64)
        linear = s.a0 + s.ag[:, 0] * (x - (low + 1) / 2)
        assert bool(((x.sqrt() >= linear - s.ae - 1e-12) & (x.sqrt() <= linear + s.ae + 1e-12)).all())


def test_chord_form_known_answers():
    # exp on [0, 1] is convex: the chord's slope e - 1, h = exp(x) - (e - 1) x is 1 at both ends, and
    # the tangent at 1/2 bounds it below, h >= h(1/2) - |exp(1/2) - (e - 1)| / 2
    a = Bound.input(torch.zeros(1, 1, dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64))[:, 0]
    y = a.exp()
    m = math.e - 1
    bottom = math.exp(0.5) - m / 2 - abs(math.exp(0.5) - m) / 2
    assert abs(float(y.ag[0, 0]) - m) < 1e-12
    assert abs(float(y.ae) - (1 - bottom) / 2) < 1e-12
    assert abs(float(y.a0) - (m * 0.5 + (1 + bottom) / 2)) < 1e-12
    # on a short interval (nearly a parabola) the chord's error is a quarter of the end slope's
    for name in ("exp", "softplus", "tanh", "sigmoid", "silu"):
        b = Bound.input(torch.full((1, 1), -0.6, dtype=torch.float64), torch.full((1, 1), -0.59, dtype=torch.float64))
        chord = getattr(b[:, 0], name)()
        end_slope = b[:, 0]._affine_chain(
            getattr(torch.nn.functional, name, getattr(torch, name, None)),
            chord.jc[:, 0] - chord.jr[:, 0],
            chord.jc[:, 0] + chord.jr[:, 0],
            chord.lo,
            chord.hi,
            b.lo[:, 0],
            b.hi[:, 0],
        )
        assert 3.5 < float(end_slope[2] / chord.ae) < 4.5, name


@pytest.mark.parametrize("name", ["tanh", "sigmoid", "silu", "softplus", "exp", "sqrt"])
def test_elementwise_affine_forms_hold_on_a_dense_grid(name):
    # the affine form alone, on 1,500 intervals (short and long, across the inflections: 0 for tanh
    # and sigmoid, +-2.3994 for SiLU) and 2,001 points of each, the ends included
    exact = {"silu": nn.functional.silu, "softplus": nn.functional.softplus}.get(name, getattr(torch, name, None))
    gen = torch.Generator().manual_seed(1)
    centre = torch.cat(
        [
            torch.randn(500, generator=gen, dtype=torch.float64) * 4,
            2.3993572805154676 * torch.sign(torch.randn(500, generator=gen, dtype=torch.float64))
            + torch.randn(500, generator=gen, dtype=torch.float64) * 1e-3,
            torch.randn(500, generator=gen, dtype=torch.float64) * 1e-3,
        ]
    )
    half = torch.rand(1500, generator=gen, dtype=torch.float64) ** 3 * 3
    lo, hi = (centre - half)[:, None], (centre + half)[:, None]
    if name == "sqrt":
        lo, hi = lo.abs().minimum(hi.abs()), lo.abs().maximum(hi.abs())
    b = getattr(Bound.input(lo, hi)[:, 0], name)()
    x = lo + torch.linspace(0, 1, 2001, dtype=torch.float64) * (hi - lo)
    y = exact(x)
    linear = b.a0[:, None] + b.ag[:, 0, None] * (x - (lo + hi) / 2)
    tol = 1e-12 * (1 + y.abs())
    assert bool(((y >= linear - b.ae[:, None] - tol) & (y <= linear + b.ae[:, None] + tol)).all())
    assert bool(((y >= b.lo[:, None] - tol) & (y <= b.hi[:, None] + tol)).all())


def test_curvature_regions_are_the_second_derivatives_sign():
    # the chord form is sound only where f is convex (f'' >= 0) or concave (f'' <= 0) on the whole
    # interval: the regions the bounds claim, checked against f'' by autograd on a dense grid
    from torchrl_salved.certify.bounds import _inflection_at, _silu_curvature

    x = torch.linspace(-12, 12, 240_001, dtype=torch.float64, requires_grad=True)
    for f, curvature in ((nn.functional.silu, _silu_curvature), (torch.tanh, _inflection_at(0.0))):
        (d1,) = torch.autograd.grad(f(x).sum(), x, create_graph=True)
        (d2,) = torch.autograd.grad(d1.sum(), x)
        sign = curvature(x.detach(), x.detach())
        assert bool((d2[sign > 0] >= -1e-12).all()) and bool((d2[sign < 0] <= 1e-12).all())
        assert 0.8 < float((sign != 0).double().mean()) <= 1.0  # the regions are not empty
    sig = torch.sigmoid(x.detach())
    d2 = sig * (1 - sig) * (1 - 2 * sig)
    sign = _inflection_at(0.0)(x.detach(), x.detach())
    assert bool((d2[sign > 0] >= 0).all()) and bool((d2[sign < 0] <= 0).all())


def test_error_symbols_cancel_through_two_layers():
    # tanh(x) - tanh(x) through a chain: tanh's linearisation error is one symbol, which [1, 1] then
    # [1, -1] cancel exactly; summed layer by layer it would count twice (2 err)
    net = nn.Sequential(nn.Linear(1, 1), nn.Tanh(), nn.Linear(1, 2), nn.Identity(), nn.Linear(2, 1)).double()
    with torch.no_grad():
        for layer, w in zip((net[0], net[2], net[4]), ([[1.0]], [[1.0], [1.0]], [[1.0, -1.0]])):
            layer.weight.copy_(torch.tensor(w))
            layer.bias.zero_()
    x = Bound.input(torch.tensor([[-0.5]], dtype=torch.float64), torch.tensor([[1.5]], dtype=torch.float64))
    with error_symbols(True):
        y = bound_module(net, x)
    assert float(y.ae.abs().max()) < 1e-12 and float((y.hi - y.lo).max()) < 1e-12
    summed = bound_module(net[4], bound_module(net[2], bound_module(net[1], bound_module(net[0], x))))
    tanh_err = float(bound_module(net[1], bound_module(net[0], x)).ae)
    assert tanh_err > 0.05 and abs(float(summed.ae) - 2 * tanh_err) < 1e-12


def test_error_symbols_in_row_chunks_are_the_same_bound(monkeypatch):
    # an ensemble of 3 members, 40 boxes: taken 7 rows at a time (a small symbol budget) or at once
    import torchrl_salved.certify.bounds as bounds

    torch.manual_seed(0)
    mlp = EnsembleMLP(3, 2, num_members=3, hidden=8, depth=3, activation=nn.SiLU).double()
    lo, hi, _ = _boxes(3, 2.0, 0.5, 3, 1)
    with error_symbols(True):
        whole = bound_module(mlp, Bound.input(lo[:40], hi[:40]))
        monkeypatch.setattr(bounds, "_SYMBOL_ELEMENTS", 7 * 3 * 8 * 8 * 3)
        chunked = bound_module(mlp, Bound.input(lo[:40], hi[:40]))
    for key in ("lo", "hi", "a0", "ag", "ae", "jc", "jr"):
        assert torch.allclose(getattr(whole, key), getattr(chunked, key), rtol=0, atol=1e-12), key
    summed = bound_module(mlp, Bound.input(lo[:40], hi[:40]))
    assert bool((whole.ae <= summed.ae + 1e-12).all()) and bool((whole.ae < summed.ae).any())


def _composed(outer: nn.Module, inner: nn.Module):
    """``outer(inner(z))`` bounded by :meth:`Bound.compose`: ``outer`` over the box of ``inner``'s range."""

    def bound_fn(z: Bound) -> Bound:
        x = bound_module(inner, z)
        n = x.mid.shape[0]
        lo, hi = torch.minimum(x.lo, x.mid), torch.maximum(x.hi, x.mid)
        y = bound_module(outer, Bound.input(torch.cat([lo, x.mid]), torch.cat([hi, x.mid])))
        return y[:n].compose(x, y.mid[n:])

    return bound_fn


def test_composed_bounds_hold_on_random_points():
    # 10^6 points: the chain rule in interval form (values and gradients) through two networks
    torch.manual_seed(4)
    inner = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2)).double()
    outer = nn.Sequential(nn.Linear(2, 16), nn.SiLU(), nn.Linear(16, 1)).double()
    _assert_encloses(lambda b: _composed(outer, inner)(b)[:, 0], lambda z: outer(inner(z))[..., 0], 3, width=0.5)
    # vector outputs, and compose's own width: never wider than the interval bound it starts from
    two = nn.Sequential(nn.Linear(2, 8), nn.Tanh(), nn.Linear(8, 2)).double()
    _assert_encloses(_composed(two, inner), lambda z: two(inner(z)), 3, width=0.5)
    z = Bound.input(-torch.ones(5, 3, dtype=torch.float64), torch.ones(5, 3, dtype=torch.float64))
    y = _composed(two, inner)(z)
    x = bound_module(inner, z)
    assert bool((y.hi - y.lo <= bound_module(two, Bound.input(x.lo, x.hi)).width() + 1e-12).all())
    with pytest.raises(ValueError, match="Bound.compose"):
        y.compose(x, y.mid)  # y is a function of 3 coordinates, x has 2


def test_unknown_modules_are_refused_by_name():
    with pytest.raises(TypeError, match="GELU"):
        bound_module(nn.GELU(), Bound.input(torch.zeros(1, 2), torch.ones(1, 2)))
    with pytest.raises(TypeError, match="bound_value: no bound for Linear"):
        bound_value(nn.Linear(2, 1), Bound.input(torch.zeros(1, 2), torch.ones(1, 2)))

"""Sound bounds of a function over boxes: intervals with a first-order (mean-value) form.

A :class:`Bound` encloses a function ``y(z)`` of a box ``z in [z_lo, z_hi]`` (``[N, n]``, one box
per row) by three things, each computed in float64:

- ``lo``, ``hi``: an interval of ``y`` over the box (interval arithmetic, ``[N, *S]``);
- ``mid``: the exact value at the box's centre ``c`` (a point evaluation);
- ``jc``, ``jr``: the centre and radius of an interval matrix ``[N, n, *S]`` that holds every
  (generalised) Jacobian ``dy/dz`` of the box.

By the mean-value theorem (Lebourg's, for the locally Lipschitz functions built here: products,
smooth activations, ReLU and clamps), ``y(z) - y(c)`` lies in ``J (z - c)`` for some ``J`` of
the interval matrix, so ``|y(z) - mid| <= sum_j r_j max(|jc_j| + jr_j)``, ``r`` the box's half
widths. Every operation intersects that first-order enclosure with the interval one
(:meth:`Bound.tight`), so differences such as ``V(x+) - V(x)`` keep the correlation that plain
interval arithmetic loses: their width shrinks with the square of the box, not linearly.

Assumptions (written beside every result that uses them): real arithmetic. Products and sums
are computed in float64 and not rounded outward (relative error ~1e-15 per operation, far below
the margins a certificate tests; :mod:`torchrl_salved.certify.exact` leaves a tolerance); the
extremes of SiLU and its derivative sit at constants known to 1e-9, enclosed with a slack.

Supported: ``nn.Linear``, ``nn.Sequential``, ``nn.Identity``, ``nn.Tanh``, ``nn.Sigmoid``,
``nn.ReLU``, ``nn.SiLU``, ``nn.Softplus`` (beta 1), the project's ``Standardizer``,
``EnsembleMLP``, ``WitnessPolicy``, ``LyapunovValue``, ``EnsembleValue`` (:func:`bound_module`,
:func:`bound_value`, :func:`bound_policy`); anything else is refused with its type named.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from torchrl_salved.models.ensemble_value import EnsembleValue
from torchrl_salved.models.layers import EnsembleMLP, Standardizer
from torchrl_salved.models.lyapunov import LyapunovValue
from torchrl_salved.models.witness import WitnessPolicy

__all__ = ["Bound", "bound_module", "bound_policy", "bound_value", "float64_copy", "interval_product"]

_SILU_MIN_X = -1.2784645427610738
"""Argmin of SiLU (``1 + x (1 - sigmoid(x)) = -x sigmoid(x) ...`` root), to 1e-12."""
_SILU_D_X = 2.3993572805154676
"""``+-`` this: the extremes of SiLU's derivative (roots of its second derivative)."""
_SLACK = 1e-9
"""Outward slack at extremes evaluated at approximate critical points."""


def float64_copy(module: nn.Module) -> nn.Module:
    """A float64 copy, in eval mode (the proof is about the real-valued function of the weights)."""
    return copy.deepcopy(module).double().eval()


def interval_product(alo, ahi, blo, bhi):
    """``[alo, ahi] * [blo, bhi]`` elementwise (broadcast): the min and max of the four products."""
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return torch.minimum(torch.minimum(p1, p2), torch.minimum(p3, p4)), torch.maximum(
        torch.maximum(p1, p2), torch.maximum(p3, p4)
    )


def _scale_jacobian(alo, ahi, jc, jr):
    """``[alo, ahi] * (jc +- jr)`` in midpoint-radius form (``a`` ``[N, *S]``, ``j`` ``[N, n, *S]``):
    centre ``ac jc``, radius ``|ac| jr + ar (|jc| + jr)`` (encloses every product)."""
    ac, ar = ((alo + ahi) / 2).unsqueeze(1), ((ahi - alo) / 2).unsqueeze(1)
    return ac * jc, ac.abs() * jr + ar * (jc.abs() + jr)


class Bound:
    """An enclosure of ``y(z)`` over boxes of ``z``: interval ``[lo, hi]``, centre value ``mid``,
    Jacobian interval ``jc +- jr`` (see the module docstring).

    Args:
        lo, hi, mid (Tensor): ``[N, *S]``. jc, jr (Tensor): ``[N, n, *S]`` (the input
            coordinate second, so that a linear layer is one matrix product).
        rad (Tensor): ``[N, n]`` half widths of the input boxes.
        finite (bool): the Jacobian bounds are finite (False after an unbounded derivative,
            e.g. ``sqrt`` at 0: unknown entries are then made unbounded, never NaN).

    Examples:
        >>> z = Bound.input(torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 3.0]]))
        >>> x, y = z[:, 0], z[:, 1]
        >>> d = x * y - x * y  # interval arithmetic alone: [-3, 3]; with the first-order form:
        >>> float(d.lo), float(d.hi)
        (-2.0, 2.0)
    """

    def __init__(self, lo, hi, mid, jc, jr, rad, finite: bool = True):
        if not finite:
            bad = torch.isnan(jc) | torch.isnan(jr)
            jc = torch.where(bad, torch.zeros_like(jc), jc)
            jr = torch.where(bad, torch.full_like(jr, math.inf), jr)
        self.lo, self.hi, self.mid, self.jc, self.jr, self.rad, self.finite = lo, hi, mid, jc, jr, rad, finite
        self._tighten()

    # construction ---------------------------------------------------------------------------
    @classmethod
    def input(cls, lo: torch.Tensor, hi: torch.Tensor) -> Bound:
        """The identity ``y = z`` over boxes ``[lo, hi]`` ``[N, n]`` (float64)."""
        lo, hi = lo.double(), hi.double()
        if lo.ndim != 2 or lo.shape != hi.shape or not bool((hi >= lo).all()):
            raise ValueError(
                f"Bound.input: lo and hi must be [N, n] with lo <= hi, got {tuple(lo.shape)}, {tuple(hi.shape)}"
            )
        n = lo.shape[1]
        eye = torch.eye(n, dtype=lo.dtype, device=lo.device).expand(lo.shape[0], n, n)
        return cls(lo, hi, (lo + hi) / 2, eye.clone(), torch.zeros_like(eye), (hi - lo) / 2)

    def _new(self, lo, hi, mid, jc, jr, finite: bool | None = None) -> Bound:
        return Bound(lo, hi, mid, jc, jr, self.rad, self.finite if finite is None else finite)

    def _tighten(self) -> None:
        """Intersect ``[lo, hi]`` with the first-order enclosure ``mid +- sum r (|jc| + jr)``."""
        rad = self.rad.reshape(*self.rad.shape, *([1] * (self.mid.ndim - 1)))
        spread = (rad * (self.jc.abs() + self.jr)).sum(1)
        if not self.finite:
            spread = torch.nan_to_num(spread, nan=math.inf)
        self.lo = torch.maximum(self.lo, self.mid - spread)
        self.hi = torch.minimum(self.hi, self.mid + spread)

    # shape ----------------------------------------------------------------------------------
    @property
    def shape(self) -> torch.Size:
        return self.mid.shape

    def extend(self, rad: torch.Tensor) -> Bound:
        """The same function of more inputs: the boxes' half widths become ``rad`` ``[N, n']``
        (``n' >= n``, the new inputs last) and the Jacobian is zero in the new coordinates."""
        extra = rad.shape[1] - self.rad.shape[1]
        if extra < 0 or not torch.equal(rad[:, : self.rad.shape[1]], self.rad):
            raise ValueError("Bound.extend: rad must start with the bound's own half widths")
        pad = torch.zeros(self.jc.shape[0], extra, *self.jc.shape[2:], dtype=self.jc.dtype, device=self.jc.device)
        return Bound(
            self.lo, self.hi, self.mid, torch.cat([self.jc, pad], 1), torch.cat([self.jr, pad], 1), rad, self.finite
        )

    def compose(self, inner: Bound, mid: torch.Tensor) -> Bound:
        """``y(z) = f(x(z))`` over ``inner``'s boxes of ``z``: ``self`` bounds ``f`` over boxes of ``x``
        that hold ``inner``'s range (``Bound.input(inner.lo, inner.hi)``), ``mid`` ``[N, *S]`` is
        ``f(inner.mid)`` exactly.

        The chain rule in interval form: every Jacobian ``df/dx dx/dz`` lies in the product of the
        two interval matrices (midpoint-radius: centre ``Jx_c Jf_c``, radius ``|Jx_c| Jf_r + Jx_r
        (|Jf_c| + Jf_r)``), with ``f``'s Jacobian taken over ``x``'s box rather than through every
        layer of ``f`` in ``z``'s coordinates: a network's absolute weights never multiply ``x``'s
        Jacobian radius, which keeps a composition over many steps from wrapping inside the network.
        """
        n_x = inner.mid.shape[-1]
        if inner.mid.ndim != 2 or self.jc.shape[:2] != (inner.mid.shape[0], n_x) or mid.shape != self.mid.shape:
            raise ValueError(
                f"Bound.compose: self must bound f over [N, {n_x}] boxes of x, inner x(z) [N, {n_x}], "
                f"mid f(inner.mid) {tuple(self.mid.shape)}; got {tuple(self.jc.shape)}, {tuple(inner.mid.shape)}, "
                f"{tuple(mid.shape)}"
            )
        fc, fr = (j.reshape(j.shape[0], n_x, -1) for j in (self.jc, self.jr))  # [N, n_x, S]
        jc = torch.bmm(inner.jc, fc)
        jr = torch.bmm(inner.jc.abs(), fr) + torch.bmm(inner.jr, fc.abs() + fr)
        shape = (inner.jc.shape[0], inner.jc.shape[1], *self.mid.shape[1:])
        return Bound(
            self.lo, self.hi, mid, jc.reshape(shape), jr.reshape(shape), inner.rad, self.finite and inner.finite
        )

    def rows(self) -> Bound:
        """``[N, K, *S] -> [N K, *S]``: the ``K`` entries of each box as boxes of their own (the
        same box repeated), so that a function of ``[M, D]`` rows can bound them."""
        n, k = self.mid.shape[0], self.mid.shape[1]
        flat = [t.reshape(n * k, *t.shape[2:]) for t in (self.lo, self.hi, self.mid)]
        jac = [t.movedim(2, 1).reshape(n * k, t.shape[1], *t.shape[3:]) for t in (self.jc, self.jr)]
        return Bound(*flat, *jac, self.rad.repeat_interleave(k, 0), self.finite)

    def unrows(self, k: int) -> Bound:
        """The inverse of :meth:`rows`: ``[N K, *S] -> [N, K, *S]``."""
        n = self.mid.shape[0] // k
        vals = [t.reshape(n, k, *t.shape[1:]) for t in (self.lo, self.hi, self.mid)]
        jac = [t.reshape(n, k, *t.shape[1:]).movedim(1, 2) for t in (self.jc, self.jr)]
        return Bound(*vals, *jac, self.rad[::k], self.finite)

    def jacobian(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(jc, jr)`` with the input coordinate last, ``[N, *S, n]``."""
        return self.jc.movedim(1, -1), self.jr.movedim(1, -1)

    def __getitem__(self, index) -> Bound:
        """Index the value dims ``[N, *S]`` (basic indexing from the front, or a row mask)."""
        index = index if isinstance(index, tuple) else (index,)
        rows, rest = index[0], index[1:]
        rad = self.rad if isinstance(rows, slice) and rows == slice(None) else self.rad[rows]
        if rad.ndim != 2:
            raise IndexError("Bound: an index must keep the box dim (dim 0)")
        jindex = (rows, slice(None), *rest)
        out = (self.lo[index], self.hi[index], self.mid[index], self.jc[jindex], self.jr[jindex])
        return Bound(*out, rad, self.finite)

    def reshape(self, *shape) -> Bound:
        """Reshape the value dims ``[N, *S] -> [N, *shape]``."""
        first, n = self.mid.shape[0], self.jc.shape[1]
        return self._new(
            self.lo.reshape(first, *shape),
            self.hi.reshape(first, *shape),
            self.mid.reshape(first, *shape),
            self.jc.reshape(first, n, *shape),
            self.jr.reshape(first, n, *shape),
        )

    def unsqueeze(self, dim: int) -> Bound:
        """Insert a value dim (``dim >= 1`` counted in ``[N, *S]``)."""
        if dim < 1:
            raise ValueError("Bound.unsqueeze: dim must be >= 1 (dim 0 is the boxes)")
        return self._new(
            self.lo.unsqueeze(dim),
            self.hi.unsqueeze(dim),
            self.mid.unsqueeze(dim),
            self.jc.unsqueeze(dim + 1),
            self.jr.unsqueeze(dim + 1),
        )

    @staticmethod
    def cat(bounds: list[Bound], dim: int = -1) -> Bound:
        """Concatenate along a value dim (default the last)."""
        if dim >= 0:
            raise ValueError("Bound.cat: give dim counted from the end")
        first = bounds[0]
        return first._new(
            torch.cat([b.lo for b in bounds], dim),
            torch.cat([b.hi for b in bounds], dim),
            torch.cat([b.mid for b in bounds], dim),
            torch.cat([b.jc for b in bounds], dim),
            torch.cat([b.jr for b in bounds], dim),
            all(b.finite for b in bounds),
        )

    def sum(self, dim: int = -1) -> Bound:
        """Sum over a value dim, counted from the end (default the last)."""
        if dim >= 0:
            raise ValueError("Bound.sum: give dim counted from the end")
        return self._new(self.lo.sum(dim), self.hi.sum(dim), self.mid.sum(dim), self.jc.sum(dim), self.jr.sum(dim))

    # arithmetic -----------------------------------------------------------------------------
    def __add__(self, other) -> Bound:
        if isinstance(other, Bound):
            return self._new(
                self.lo + other.lo,
                self.hi + other.hi,
                self.mid + other.mid,
                self.jc + other.jc,
                self.jr + other.jr,
                self.finite and other.finite,
            )
        c = torch.as_tensor(other, dtype=self.mid.dtype, device=self.mid.device)
        return self._new(self.lo + c, self.hi + c, self.mid + c, self.jc, self.jr)

    __radd__ = __add__

    def __neg__(self) -> Bound:
        return self._new(-self.hi, -self.lo, -self.mid, -self.jc, self.jr)

    def __sub__(self, other) -> Bound:
        return self + (-other)

    def __rsub__(self, other) -> Bound:
        return (-self) + other

    def __mul__(self, other) -> Bound:
        if isinstance(other, Bound):
            return self._mul_bound(other)
        c = torch.as_tensor(other, dtype=self.mid.dtype, device=self.mid.device)
        lo, hi = torch.minimum(self.lo * c, self.hi * c), torch.maximum(self.lo * c, self.hi * c)
        return self._new(lo, hi, self.mid * c, self.jc * c, self.jr * c.abs())

    __rmul__ = __mul__

    def _mul_bound(self, other: Bound) -> Bound:
        """``y = a b``: ``dy = a db + b da`` with ``a``, ``b`` over the box."""
        lo, hi = interval_product(self.lo, self.hi, other.lo, other.hi)
        c1, r1 = _scale_jacobian(self.lo, self.hi, other.jc, other.jr)
        c2, r2 = _scale_jacobian(other.lo, other.hi, self.jc, self.jr)
        return self._new(lo, hi, self.mid * other.mid, c1 + c2, r1 + r2, self.finite and other.finite)

    def square(self) -> Bound:
        """``y = a^2`` (tighter than ``a * a``: never negative)."""
        lo2, hi2 = self.lo.pow(2), self.hi.pow(2)
        straddle = (self.lo <= 0) & (self.hi >= 0)
        lo = torch.where(straddle, torch.zeros_like(lo2), torch.minimum(lo2, hi2))
        hi = torch.maximum(lo2, hi2)
        return self._chain(lo, hi, self.mid.pow(2), 2 * self.lo, 2 * self.hi)

    def linear(self, weight: torch.Tensor, bias: torch.Tensor | None = None) -> Bound:
        """``y = x W^T + b`` over the last value dim; ``weight`` ``[O, I]`` or member-stacked
        ``[E, O, I]`` applied to ``x`` ``[N, E, I]`` (``b`` ``[O]`` or ``[E, O]``)."""
        w = weight.to(self.mid)
        c, r = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2
        if w.ndim == 2:
            wt, at = w.T, w.abs().T
            yc, yr, mid = c @ wt, r @ at, self.mid @ wt
            jc, jr = self.jc @ wt, self.jr @ at
        else:  # x [N, E, I], jacobian [N, n, E, I]; members as the batch of a product
            wt, at = w.transpose(1, 2), w.abs().transpose(1, 2)  # [E, I, O]
            yc, yr = _members(c, wt), _members(r, at)
            mid = _members(self.mid, wt)
            jc, jr = _members(self.jc, wt), _members(self.jr, at)
        if bias is not None:
            b = bias.to(self.mid)
            yc, mid = yc + b, mid + b
        return self._new(yc - yr, yc + yr, mid, jc, jr)

    # elementwise functions ------------------------------------------------------------------
    def _chain(self, lo, hi, mid, dlo, dhi, finite: bool | None = None) -> Bound:
        """``y = f(a)`` with ``f(a)`` in ``[lo, hi]`` and ``f'`` in ``[dlo, dhi]`` over the box."""
        jc, jr = _scale_jacobian(dlo, dhi, self.jc, self.jr)
        return self._new(lo, hi, mid, jc, jr, finite)

    def _monotone(self, f, df_range) -> Bound:
        dlo, dhi = df_range(self.lo, self.hi)
        return self._chain(f(self.lo), f(self.hi), f(self.mid), dlo, dhi)

    def tanh(self) -> Bound:
        return self._monotone(torch.tanh, _bell_range(lambda x: 1 - torch.tanh(x).pow(2)))

    def sigmoid(self) -> Bound:
        return self._monotone(torch.sigmoid, _bell_range(lambda x: torch.sigmoid(x) * (1 - torch.sigmoid(x))))

    def softplus(self) -> Bound:
        return self._monotone(nn.functional.softplus, lambda lo, hi: (torch.sigmoid(lo), torch.sigmoid(hi)))

    def exp(self) -> Bound:
        return self._monotone(torch.exp, lambda lo, hi: (torch.exp(lo), torch.exp(hi)))

    def relu(self) -> Bound:
        return self.clamp(0.0, math.inf)

    def clamp(self, low: float | torch.Tensor, high: float | torch.Tensor) -> Bound:
        """``y = clamp(a, low, high)``; the derivative is 1 strictly inside, 0 outside, ``[0, 1]`` at a kink."""
        low = torch.as_tensor(low, dtype=self.mid.dtype, device=self.mid.device)
        high = torch.as_tensor(high, dtype=self.mid.dtype, device=self.mid.device)
        inside = (self.lo > low) & (self.hi < high)
        touches = (self.hi >= low) & (self.lo <= high)
        f = lambda x: torch.minimum(torch.maximum(x, low), high)  # noqa: E731
        return self._chain(f(self.lo), f(self.hi), f(self.mid), inside.to(self.mid), touches.to(self.mid))

    def silu(self) -> Bound:
        """SiLU ``x sigmoid(x)``: decreasing below ``-1.278``, increasing above."""
        f = nn.functional.silu
        lo = torch.minimum(
            torch.minimum(f(self.lo), f(self.hi)), f(self.lo.clamp_min(_SILU_MIN_X).minimum(self.hi)) - _SLACK
        )
        hi = torch.maximum(f(self.lo), f(self.hi))

        def d(x):
            s = torch.sigmoid(x)
            return s * (1 + x * (1 - s))

        pts = [d(self.lo), d(self.hi)]
        for crit in (-_SILU_D_X, _SILU_D_X):
            pts.append(d(torch.minimum(torch.maximum(torch.full_like(self.lo, crit), self.lo), self.hi)))
        ds = torch.stack(pts)
        return self._chain(lo, hi, f(self.mid), ds.amin(0) - _SLACK, ds.amax(0) + _SLACK)

    def cos(self) -> Bound:
        return self._trig(0.0)

    def sin(self) -> Bound:
        return self._trig(math.pi / 2)

    def _trig(self, phase: float) -> Bound:
        """``cos(a - phase)`` (``phase = pi/2``: ``sin``); derivative ``-sin(a - phase)``."""
        shifted = self - phase
        lo, hi = _cos_range(shifted.lo, shifted.hi)
        slo, shi = _cos_range(shifted.lo - math.pi / 2, shifted.hi - math.pi / 2)  # sin = cos(. - pi/2)
        return shifted._chain(lo, hi, torch.cos(shifted.mid), -shi, -slo)

    def sqrt(self) -> Bound:
        """``sqrt(a)`` of ``a >= 0`` (negative parts clamped to 0); unbounded derivative at 0."""
        lo, hi = self.lo.clamp_min(0), self.hi.clamp_min(0)
        dlo = 0.5 / torch.sqrt(hi)
        dhi = 0.5 / torch.sqrt(lo)
        finite = self.finite and bool((lo > 0).all())
        return self._chain(torch.sqrt(lo), torch.sqrt(hi), torch.sqrt(self.mid.clamp_min(0)), dlo, dhi, finite)

    def width(self) -> torch.Tensor:
        return self.hi - self.lo


def _members(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``x [..., E, I] @ w [E, I, O] -> [..., E, O]``: each member's product, as one batched product."""
    lead = x.shape[:-2]
    e, i = x.shape[-2], x.shape[-1]
    flat = x.reshape(-1, e, i).transpose(0, 1)  # [E, M, I]
    out = torch.bmm(flat, w)  # [E, M, O]
    return out.transpose(0, 1).reshape(*lead, e, w.shape[-1])


def _bell_range(fprime):
    """Range of a derivative that is even, largest at 0 and falling away from it (tanh', sigmoid')."""

    def rng(lo, hi):
        near = torch.minimum(torch.maximum(torch.zeros_like(lo), lo), hi)
        far = torch.where(lo.abs() > hi.abs(), lo, hi)
        return fprime(far), fprime(near)

    return rng


def _cos_range(lo: torch.Tensor, hi: torch.Tensor):
    """The range of ``cos`` over ``[lo, hi]``."""
    two_pi = 2 * math.pi
    clo, chi = torch.cos(lo), torch.cos(hi)
    vmin, vmax = torch.minimum(clo, chi), torch.maximum(clo, chi)
    has_max = torch.ceil(lo / two_pi) <= torch.floor(hi / two_pi)
    has_min = torch.ceil((lo - math.pi) / two_pi) <= torch.floor((hi - math.pi) / two_pi)
    full = (hi - lo) >= two_pi
    vmax = torch.where(has_max | full, torch.ones_like(vmax), vmax)
    vmin = torch.where(has_min | full, -torch.ones_like(vmin), vmin)
    return vmin, vmax


_ACTIVATIONS = {
    nn.Tanh: Bound.tanh,
    nn.Sigmoid: Bound.sigmoid,
    nn.ReLU: Bound.relu,
    nn.SiLU: Bound.silu,
    nn.Identity: lambda b: b,
}


def bound_module(module: nn.Module, x: Bound) -> Bound:
    """Propagate ``x`` ``[N, ..., I]`` through ``module``: linear layers, activations, sequences,
    a ``Standardizer``, or an ``EnsembleMLP`` (``x`` ``[N, I]`` -> ``[N, E, O]``, every member).

    Raises:
        TypeError: naming the module type, for anything else.
    """
    if isinstance(module, nn.Sequential):
        for layer in module:
            x = bound_module(layer, x)
        return x
    if isinstance(module, nn.Linear):
        return x.linear(module.weight.detach(), None if module.bias is None else module.bias.detach())
    if isinstance(module, Standardizer):
        return (x - module.mean.detach().double()) * (1.0 / module.std.detach().double())
    if isinstance(module, nn.Softplus):
        if module.beta != 1:
            raise TypeError("bound_module: nn.Softplus with beta != 1 is not supported")
        return x.softplus()
    if isinstance(module, EnsembleMLP):
        return _bound_ensemble_mlp(module, x)
    fn = _ACTIVATIONS.get(type(module))
    if fn is None:
        raise TypeError(f"bound_module: no bound for {type(module).__name__}")
    return fn(x)


def _bound_ensemble_mlp(mlp: EnsembleMLP, x: Bound) -> Bound:
    """Every member of ``mlp`` on the same input ``[N, I]`` -> ``[N, E, O]``."""
    act = _ACTIVATIONS.get(type(mlp.activation))
    if act is None:
        raise TypeError(f"bound_module: no bound for the activation {type(mlp.activation).__name__} of EnsembleMLP")
    num = mlp.num_members
    h = x.unsqueeze(1)  # [N, 1, I], jacobian [N, n, 1, I]
    values = (t.expand(t.shape[0], num, t.shape[-1]) for t in (h.lo, h.hi, h.mid))
    jacobians = (t.expand(t.shape[0], t.shape[1], num, t.shape[-1]) for t in (h.jc, h.jr))
    h = Bound(*values, *jacobians, h.rad, h.finite)
    for i, layer in enumerate(mlp.layers):
        w = layer.weight.detach().transpose(1, 2)  # [E, O, I]
        h = h.linear(w, layer.bias.detach()[:, 0, :])
        if i < len(mlp.layers) - 1:
            h = act(h)
    return h


def bound_policy(policy: nn.Module, obs: Bound) -> Bound:
    """Bounds of a policy's action ``[N, D_act]`` over boxes: a ``WitnessPolicy`` or a
    ``LinearFeedback`` (``u = K (x - goal)``, unclipped)."""
    if isinstance(policy, WitnessPolicy):
        h = bound_module(policy.net, bound_module(policy.norm, obs)).tanh()
        return h * policy.action_half.double() + policy.action_mid.double()
    gain = getattr(policy, "gain", None)
    if isinstance(gain, torch.Tensor) and hasattr(policy, "goal"):
        return (obs - policy.goal.double()).linear(gain.detach())
    raise TypeError(f"bound_policy: no bound for {type(policy).__name__}")


def bound_value(value: nn.Module, obs: Bound) -> Bound:
    """Bounds of a value ``[N]`` over boxes of observations ``obs`` ``[N, D_obs]``.

    ``LyapunovValue`` (``s_v (l_l ||e||^2 + ||Vnet(z) e||^2)``), ``EnsembleValue`` (``scale
    (mean + p/sqrt(K) std)`` over members, its head applied), or any module with a method
    ``bound(obs: Bound) -> Bound`` (e.g. :class:`~torchrl_salved.certify.QuadraticValue`).
    """
    custom = getattr(value, "bound", None)
    if callable(custom):
        return custom(obs)
    if isinstance(value, LyapunovValue):
        e = obs - value.goal.double()
        z = bound_module(value.standardizer, e)
        mat = bound_module(value.net, z).reshape(value.n_v, value.state_dim)  # [N, n_V, D]
        ne = (mat * e.unsqueeze(1)).sum(-1)  # [N, n_V]
        quad = e.square().sum(-1) * value.l_l + ne.square().sum(-1)
        return quad * float(value.s_v)
    if isinstance(value, EnsembleValue):
        out = bound_module(value.net, bound_module(value.norm, obs))[:, :, 0]  # [N, K]
        if value.head == "softplus":
            out = out.softplus()
        elif value.head == "clamp":
            out = out.relu()
        k = value.num_members
        mean = out.sum(-1) * (1.0 / k)
        v = mean
        if k > 1 and value.pessimism != 0:
            var = (out - mean.unsqueeze(1)).square().sum(-1) * (1.0 / k)
            v = mean + var.sqrt() * (value.pessimism / math.sqrt(k))
        return v * value.scale
    raise TypeError(f"bound_value: no bound for {type(value).__name__}")

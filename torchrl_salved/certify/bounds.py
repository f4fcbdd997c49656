"""Sound bounds of a function over boxes: intervals with a first-order (mean-value) form.

A :class:`Bound` encloses a function ``y(z)`` of a box ``z in [z_lo, z_hi]`` (``[N, n]``, one box
per row) by three things, each computed in float64:

- ``lo``, ``hi``: an interval of ``y`` over the box (interval arithmetic, ``[N, *S]``);
- ``mid``: the exact value at the box's centre ``c`` (a point evaluation);
- ``jc``, ``jr``: the centre and radius of an interval matrix ``[N, n, *S]`` that holds every
  (generalised) Jacobian ``dy/dz`` of the box;
- ``a0``, ``ag``, ``ae``: an affine form, ``y(z) in a0 + ag . (z - c) + [-ae, ae]`` for every
  ``z`` of the box (``ag`` ``[N, n, *S]``, ``ae >= 0``): affine arithmetic, the first-order
  part exact and each nonlinearity's error a second-order remainder (below).

By the mean-value theorem (Lebourg's, for the locally Lipschitz functions built here: products,
smooth activations, ReLU and clamps), ``y(z) - y(c)`` lies in ``J (z - c)`` for some ``J`` of
the interval matrix, so ``|y(z) - mid| <= sum_j r_j max(|jc_j| + jr_j)``, ``r`` the box's half
widths. Every operation intersects that first-order enclosure with the interval one
(:meth:`Bound.tight`), so differences such as ``V(x+) - V(x)`` keep the correlation that plain
interval arithmetic loses: their width shrinks with the square of the box, not linearly.

The affine form (Stolfi and de Figueiredo's affine arithmetic; a zonotope per output, as DeepZ,
Singh et al. 2018) is a third enclosure, intersected with the two others. A linear map is exact on
it; a product ``a b`` keeps ``a0 b + b0 a`` and bounds the product of the two remainders; an
elementwise ``f`` with ``f'`` in ``[d_lo, d_hi]`` over its input interval ``[l, u]`` is written
``f(x) = s x + h(x)`` with the slope ``s`` one of ``d_lo``, ``d_hi``, so that ``h`` is monotone and
lies in ``[h(l), h(u)]``; or, where ``f`` is convex or concave on all of ``[l, u]`` (its second
derivative's sign: SiLU between its inflections ``+-2.3994``, tanh and sigmoid on either side of 0,
softplus and exp everywhere, sqrt concave), ``s`` the chord's slope: ``h`` is then convex (concave),
largest (smallest) at an end, and the tangent at the centre bounds it on the other side. The
smaller of the errors is kept; on a parabola ``k x^2 / 2`` the chord's is ``k w^2 / 16``, the end
slope's ``k w^2 / 4``. The mean-value form's error is the Jacobian's interval radius, which grows
through every layer's absolute weights; the affine form's is each activation's distance from a
line, carried through the layers as an interval; within ``error_symbols(True)``, a network's
(a sequence of linear layers and activations, an ``EnsembleMLP``) as a symbol of its own to the
network's output, so that later layers combine the errors with their signs (DeepZ). Measured on a
trained SALVED run (``benchmarks/results/certified/tightness_round11.md``): with the chord slope the
decrease's bound is 1.3-4.3 times the sampled range on boxes 0.1 wide and 2.4-33 times on boxes 0.4
wide (the end slopes alone: 1.9-15 and 7-190 times, round ten's ``tightness.md``); with the error
symbols 1.2-2.7 and 1.8-17 times, for 3.6 times the seconds per bound pass.

Assumptions (written beside every result that uses them): real arithmetic. Products and sums
are computed in float64 and not rounded outward (relative error ~1e-15 per operation, far below
the margins a certificate tests; :mod:`torchrl_salved.certify.exact` leaves a tolerance); the
extremes of SiLU and its derivative sit at constants known to 1e-9, enclosed with a slack, and
the chord slope is used on SiLU only on intervals at least 1e-6 from its inflections.

The affine form of a Bound built from the two others (``affine=None``) is the mean-value form
itself: ``a0 = mid``, ``ag = jc``, ``ae = sum_j r_j jr_j``.

Supported: ``nn.Linear``, ``nn.Sequential``, ``nn.Identity``, ``nn.Tanh``, ``nn.Sigmoid``,
``nn.ReLU``, ``nn.SiLU``, ``nn.Softplus`` (beta 1), the project's ``Standardizer``,
``EnsembleMLP``, ``WitnessPolicy``, ``LyapunovValue``, ``EnsembleValue`` (:func:`bound_module`,
:func:`bound_value`, :func:`bound_policy`); anything else is refused with its type named.
"""

from __future__ import annotations

import contextlib
import copy
import math

import torch
from torch import nn

from torchrl_salved.models.ensemble_value import EnsembleValue
from torchrl_salved.models.layers import EnsembleMLP, Standardizer
from torchrl_salved.models.lyapunov import LyapunovValue
from torchrl_salved.models.witness import WitnessPolicy

__all__ = [
    "Bound",
    "affine_forms",
    "bound_module",
    "bound_policy",
    "bound_value",
    "error_symbols",
    "float64_copy",
    "interval_product",
]

_SILU_MIN_X = -1.2784645427610738
"""Argmin of SiLU (``1 + x (1 - sigmoid(x)) = -x sigmoid(x) ...`` root), to 1e-12."""
_SILU_D_X = 2.3993572805154676
"""``+-`` this: the extremes of SiLU's derivative (roots of its second derivative)."""
_SLACK = 1e-9
"""Outward slack at extremes evaluated at approximate critical points."""


@contextlib.contextmanager
def _switched(flag: list, enabled: bool):
    """``flag[0] = enabled`` within the block (a module switch, restored after)."""
    before = flag[0]
    flag[0] = bool(enabled)
    try:
        yield
    finally:
        flag[0] = before


_AFFINE = [True]
"""Whether operations build their own affine form (else the mean-value form's; see :func:`affine_forms`)."""


@contextlib.contextmanager
def affine_forms(enabled: bool):
    """Within the block, operations build their own affine form (``True``, the default outside) or
    take the mean-value form's (``False``: the interval and mean-value enclosures only, to measure
    what the affine form adds; every bound stays sound either way).

    Examples:
        >>> b = Bound.input(torch.tensor([[1.9]]), torch.tensor([[2.1]]))[:, 0]
        >>> with affine_forms(False):
        ...     old = (b * 0.5).square() - b.square()
        >>> new = (b * 0.5).square() - b.square()  # exact range [-3.3075, -2.7075]
        >>> round(float(old.hi - old.lo), 4), round(float(new.hi - new.lo), 4)
        (0.65, 0.6125)
    """
    with _switched(_AFFINE, enabled):
        yield


_SYMBOLS = [False]
"""Whether a network's activation errors are kept as symbols to its output (see :func:`error_symbols`)."""


@contextlib.contextmanager
def error_symbols(enabled: bool):
    """Within the block, a network's activation errors are kept as symbols of their own to its output
    (``True``: :func:`_bound_layers`, tighter, about three times the seconds per box on the trained
    SALVED runs) or summed layer by layer (``False``, the default outside); every bound stays sound
    either way.

    Examples:
        >>> net = nn.Sequential(nn.Linear(1, 1), nn.Tanh(), nn.Linear(1, 2), nn.Linear(2, 1)).double()
        >>> with torch.no_grad():
        ...     _ = net[0].weight.fill_(1.0), net[2].weight.fill_(1.0), net[3].weight.copy_(torch.tensor([[1.0, -1.0]]))
        ...     _ = [layer.bias.zero_() for layer in (net[0], net[2], net[3])]
        >>> x = Bound.input(torch.tensor([[-0.5]]), torch.tensor([[1.5]]))  # the net is tanh(x) - tanh(x)
        >>> with error_symbols(True):
        ...     kept = bound_module(net, x)
        >>> float(kept.ae), round(float(bound_module(net, x).ae), 4)
        (0.0, 0.6327)
    """
    with _switched(_SYMBOLS, enabled):
        yield


def float64_copy(module: nn.Module) -> nn.Module:
    """A float64 copy, in eval mode (the proof is about the real-valued function of the weights)."""
    return copy.deepcopy(module).double().eval()


def interval_product(alo, ahi, blo, bhi):
    """``[alo, ahi] * [blo, bhi]`` elementwise (broadcast): the min and max of the four products."""
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return torch.minimum(torch.minimum(p1, p2), torch.minimum(p3, p4)), torch.maximum(
        torch.maximum(p1, p2), torch.maximum(p3, p4)
    )


def _sane_affine(a0, ag, ae):
    """An affine form with no NaN: an element whose form is not finite becomes ``0 +- inf`` (no enclosure)."""
    lead = ag.shape[1]
    bad = ~torch.isfinite(a0) | ~torch.isfinite(ae) | ~torch.isfinite(ag).all(1)
    if not bool(bad.any()):
        return a0, ag, ae
    zero = torch.zeros_like(a0)
    bad_g = bad.unsqueeze(1).expand(bad.shape[0], lead, *bad.shape[1:])
    return (
        torch.where(bad, zero, a0),
        torch.where(bad_g, torch.zeros_like(ag), ag),
        torch.where(bad, torch.full_like(ae, math.inf), ae),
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
        affine (tuple of Tensor, optional): ``(a0 [N, *S], ag [N, n, *S], ae [N, *S])``, the affine
            form relative to the boxes' centres (module docstring). Default None: the mean-value form's.

    Examples:
        >>> z = Bound.input(torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 3.0]]))
        >>> x, y = z[:, 0], z[:, 1]
        >>> d = x * y - x * y  # interval arithmetic alone: [-3, 3]; the first-order form: [-2, 2]
        >>> float(d.lo), float(d.hi)  # the affine form: 0 but twice the product of the deviations
        (-1.0, 1.0)
    """

    def __init__(self, lo, hi, mid, jc, jr, rad, finite: bool = True, affine=None):
        if not finite:
            bad = torch.isnan(jc) | torch.isnan(jr)
            jc = torch.where(bad, torch.zeros_like(jc), jc)
            jr = torch.where(bad, torch.full_like(jr, math.inf), jr)
        self.lo, self.hi, self.mid, self.jc, self.jr, self.rad, self.finite = lo, hi, mid, jc, jr, rad, finite
        self.pieces = None  # an elementwise f's linearisation (slope, offset, err), where one made it (_chain)
        if affine is None or not _AFFINE[0]:  # the mean-value form's: y - mid in jc (z - c) +- sum_j r_j jr_j
            affine = (mid, jc, (self._rad_like() * jr).sum(1))
        self.a0, self.ag, self.ae = _sane_affine(*affine)
        self._tighten()

    def _rad_like(self) -> torch.Tensor:
        """``rad`` ``[N, n]`` shaped to multiply a Jacobian ``[N, n, *S]``."""
        return self.rad.reshape(*self.rad.shape, *([1] * (self.mid.ndim - 1)))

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

    def _new(self, lo, hi, mid, jc, jr, finite: bool | None = None, affine=None) -> Bound:
        return Bound(lo, hi, mid, jc, jr, self.rad, self.finite if finite is None else finite, affine)

    def _tighten(self) -> None:
        """Intersect ``[lo, hi]`` with the first-order enclosure ``mid +- sum r (|jc| + jr)`` and the
        affine one ``a0 +- (sum r |ag| + ae)``."""
        rad = self._rad_like()
        spread = (rad * (self.jc.abs() + self.jr)).sum(1)
        if not self.finite:
            spread = torch.nan_to_num(spread, nan=math.inf)
        a_lo, a_hi = self.affine_interval()
        lo = torch.maximum(torch.maximum(self.lo, self.mid - spread), a_lo)
        hi = torch.minimum(torch.minimum(self.hi, self.mid + spread), a_hi)
        crossed = lo > hi  # only by rounding (three enclosures of one value): meet in the middle
        self.lo = torch.where(crossed, (lo + hi) / 2, lo)
        self.hi = torch.where(crossed, (lo + hi) / 2, hi)

    def affine_interval(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The affine form's own interval ``a0 +- (sum_j r_j |ag_j| + ae)`` ``[N, *S]`` (tests compare it)."""
        spread = self._remainder()
        return self.a0 - spread, self.a0 + spread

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
        affine = (self.a0, torch.cat([self.ag, pad], 1), self.ae)  # constant in the new inputs
        return Bound(
            self.lo,
            self.hi,
            self.mid,
            torch.cat([self.jc, pad], 1),
            torch.cat([self.jr, pad], 1),
            rad,
            self.finite,
            affine,
        )

    def compose(self, inner: Bound, mid: torch.Tensor, centre: torch.Tensor | None = None) -> Bound:
        """``y(z) = f(x(z))`` over ``inner``'s boxes of ``z``: ``self`` bounds ``f`` over boxes of ``x``
        that hold ``inner``'s range and ``inner.mid``, ``mid`` ``[N, *S]`` is ``f(inner.mid)`` exactly,
        ``centre`` ``[N, n_x]`` the centres of those boxes of ``x`` (default: of
        ``[min(inner.lo, inner.mid), max(inner.hi, inner.mid)]``, the boxes the tube bounds ``f`` over).

        The affine forms compose exactly in their linear parts: with ``f in f0 + F (x - centre) +- fe``
        and ``x in x0 + X (z - c) +- xe``, ``f(x(z)) in f0 + F (x0 - centre) + F X (z - c) +- (|F| xe + fe)``.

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
        if centre is None:
            centre = (torch.minimum(inner.lo, inner.mid) + torch.maximum(inner.hi, inner.mid)) / 2
        fg = self.ag.reshape(self.ag.shape[0], n_x, -1)  # [N, n_x, S]
        flat = self.a0.reshape(self.a0.shape[0], -1)
        a0 = flat + torch.bmm((inner.a0 - centre).unsqueeze(1), fg)[:, 0]
        ae = self.ae.reshape(flat.shape) + torch.bmm(inner.ae.unsqueeze(1), fg.abs())[:, 0]
        affine = (a0.reshape(self.a0.shape), torch.bmm(inner.ag, fg).reshape(shape), ae.reshape(self.a0.shape))
        return Bound(
            self.lo,
            self.hi,
            mid,
            jc.reshape(shape),
            jr.reshape(shape),
            inner.rad,
            self.finite and inner.finite,
            affine,
        )

    def rows(self) -> Bound:
        """``[N, K, *S] -> [N K, *S]``: the ``K`` entries of each box as boxes of their own (the
        same box repeated), so that a function of ``[M, D]`` rows can bound them."""
        n, k = self.mid.shape[0], self.mid.shape[1]
        flat = [t.reshape(n * k, *t.shape[2:]) for t in (self.lo, self.hi, self.mid, self.a0, self.ae)]
        jac = [t.movedim(2, 1).reshape(n * k, t.shape[1], *t.shape[3:]) for t in (self.jc, self.jr, self.ag)]
        affine = (flat[3], jac[2], flat[4])
        return Bound(*flat[:3], *jac[:2], self.rad.repeat_interleave(k, 0), self.finite, affine)

    def unrows(self, k: int) -> Bound:
        """The inverse of :meth:`rows`: ``[N K, *S] -> [N, K, *S]``."""
        n = self.mid.shape[0] // k
        vals = [t.reshape(n, k, *t.shape[1:]) for t in (self.lo, self.hi, self.mid, self.a0, self.ae)]
        jac = [t.reshape(n, k, *t.shape[1:]).movedim(1, 2) for t in (self.jc, self.jr, self.ag)]
        return Bound(*vals[:3], *jac[:2], self.rad[::k], self.finite, (vals[3], jac[2], vals[4]))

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
        return Bound(*out, rad, self.finite, (self.a0[index], self.ag[jindex], self.ae[index]))

    def reshape(self, *shape) -> Bound:
        """Reshape the value dims ``[N, *S] -> [N, *shape]``."""
        first, n = self.mid.shape[0], self.jc.shape[1]
        return self._new(
            self.lo.reshape(first, *shape),
            self.hi.reshape(first, *shape),
            self.mid.reshape(first, *shape),
            self.jc.reshape(first, n, *shape),
            self.jr.reshape(first, n, *shape),
            affine=(self.a0.reshape(first, *shape), self.ag.reshape(first, n, *shape), self.ae.reshape(first, *shape)),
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
            affine=(self.a0.unsqueeze(dim), self.ag.unsqueeze(dim + 1), self.ae.unsqueeze(dim)),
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
            tuple(torch.cat([getattr(b, f) for b in bounds], dim) for f in ("a0", "ag", "ae")),
        )

    def sum(self, dim: int = -1) -> Bound:
        """Sum over a value dim, counted from the end (default the last)."""
        if dim >= 0:
            raise ValueError("Bound.sum: give dim counted from the end")
        affine = (self.a0.sum(dim), self.ag.sum(dim), self.ae.sum(dim))
        return self._new(
            self.lo.sum(dim), self.hi.sum(dim), self.mid.sum(dim), self.jc.sum(dim), self.jr.sum(dim), affine=affine
        )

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
                (self.a0 + other.a0, self.ag + other.ag, self.ae + other.ae),
            )
        c = torch.as_tensor(other, dtype=self.mid.dtype, device=self.mid.device)
        return self._new(
            self.lo + c, self.hi + c, self.mid + c, self.jc, self.jr, affine=(self.a0 + c, self.ag, self.ae)
        )

    __radd__ = __add__

    def __neg__(self) -> Bound:
        return self._new(-self.hi, -self.lo, -self.mid, -self.jc, self.jr, affine=(-self.a0, -self.ag, self.ae))

    def __sub__(self, other) -> Bound:
        return self + (-other)

    def __rsub__(self, other) -> Bound:
        return (-self) + other

    def __mul__(self, other) -> Bound:
        if isinstance(other, Bound):
            return self._mul_bound(other)
        c = torch.as_tensor(other, dtype=self.mid.dtype, device=self.mid.device)
        lo, hi = torch.minimum(self.lo * c, self.hi * c), torch.maximum(self.lo * c, self.hi * c)
        affine = (self.a0 * c, self.ag * c, self.ae * c.abs())
        return self._new(lo, hi, self.mid * c, self.jc * c, self.jr * c.abs(), affine=affine)

    __rmul__ = __mul__

    def _remainder(self) -> torch.Tensor:
        """``|y - a0| <= this`` over the box: the affine form's deviation from its centre ``[N, *S]``."""
        return (self._rad_like() * self.ag.abs()).sum(1) + self.ae

    def _mul_bound(self, other: Bound) -> Bound:
        """``y = a b``: ``dy = a db + b da`` with ``a``, ``b`` over the box; affine: ``a0 b + b0 a``
        and the product of the two deviations from the centres, bounded."""
        lo, hi = interval_product(self.lo, self.hi, other.lo, other.hi)
        c1, r1 = _scale_jacobian(self.lo, self.hi, other.jc, other.jr)
        c2, r2 = _scale_jacobian(other.lo, other.hi, self.jc, self.jr)
        a0, b0 = self.a0, other.a0
        ae = a0.abs() * other.ae + b0.abs() * self.ae + self._remainder() * other._remainder()
        affine = (a0 * b0, a0.unsqueeze(1) * other.ag + b0.unsqueeze(1) * self.ag, ae)
        return self._new(lo, hi, self.mid * other.mid, c1 + c2, r1 + r2, self.finite and other.finite, affine)

    def square(self) -> Bound:
        """``y = a^2`` (tighter than ``a * a``: never negative); affine: ``(a0 + d)^2`` with
        ``d^2`` in ``[0, s^2]``, ``s`` the deviation's bound."""
        lo2, hi2 = self.lo.pow(2), self.hi.pow(2)
        straddle = (self.lo <= 0) & (self.hi >= 0)
        lo = torch.where(straddle, torch.zeros_like(lo2), torch.minimum(lo2, hi2))
        hi = torch.maximum(lo2, hi2)
        jc, jr = _scale_jacobian(2 * self.lo, 2 * self.hi, self.jc, self.jr)
        half = self._remainder().pow(2) / 2
        affine = (self.a0.pow(2) + half, 2 * self.a0.unsqueeze(1) * self.ag, 2 * self.a0.abs() * self.ae + half)
        return self._new(lo, hi, self.mid.pow(2), jc, jr, affine=affine)

    def linear(self, weight: torch.Tensor, bias: torch.Tensor | None = None) -> Bound:
        """``y = x W^T + b`` over the last value dim; ``weight`` ``[O, I]`` or member-stacked
        ``[E, O, I]`` applied to ``x`` ``[N, E, I]`` (``b`` ``[O]`` or ``[E, O]``)."""
        w = weight.to(self.mid)
        c, r = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2
        if w.ndim == 2:
            wt, at = w.T, w.abs().T
            yc, yr, mid = c @ wt, r @ at, self.mid @ wt
            jc, jr = self.jc @ wt, self.jr @ at
            a0, ag, ae = self.a0 @ wt, self.ag @ wt, self.ae @ at
        else:  # x [N, E, I], jacobian [N, n, E, I]; members as the batch of a product
            wt, at = w.transpose(1, 2), w.abs().transpose(1, 2)  # [E, I, O]
            yc, yr = _members(c, wt), _members(r, at)
            mid = _members(self.mid, wt)
            jc, jr = _members(self.jc, wt), _members(self.jr, at)
            a0, ag, ae = _members(self.a0, wt), _members(self.ag, wt), _members(self.ae, at)
        if bias is not None:
            b = bias.to(self.mid)
            yc, mid, a0 = yc + b, mid + b, a0 + b
        return self._new(yc - yr, yc + yr, mid, jc, jr, affine=(a0, ag, ae))

    # elementwise functions ------------------------------------------------------------------
    def _chain(
        self, lo, hi, mid, dlo, dhi, finite: bool | None = None, f=None, domain=None, df=None, curvature=None
    ) -> Bound:
        """``y = f(a)`` with ``f(a)`` in ``[lo, hi]`` and ``f'`` in ``[dlo, dhi]`` over the box
        (``f`` itself, elementwise, for the affine form: the module docstring; ``domain`` ``(l, u)``,
        the interval of ``a`` those ranges hold on, default ``[a.lo, a.hi]``; ``df`` ``f'`` and
        ``curvature`` ``(l, u) -> +1 / -1 / 0`` where ``f`` is convex / concave / neither on ``[l, u]``,
        for the chord slope of :meth:`_chord_chain`)."""
        jc, jr = _scale_jacobian(dlo, dhi, self.jc, self.jr)
        affine = pieces = None
        if f is not None and _AFFINE[0]:
            a_lo, a_hi = domain or (self.lo, self.hi)
            pieces = self._affine_chain(f, dlo, dhi, lo, hi, a_lo, a_hi)
            if df is not None and curvature is not None:
                pieces = self._smaller_error(pieces, self._chord_chain(f, df, curvature(a_lo, a_hi), a_lo, a_hi))
            slope, offset, err = pieces
            affine = (slope * self.a0 + offset, slope.unsqueeze(1) * self.ag, slope.abs() * self.ae + err)
        out = self._new(lo, hi, mid, jc, jr, finite, affine)
        out.pieces = pieces  # f(a) in slope a + offset +- err on a's interval (the symbolic layers read it)
        return out

    @staticmethod
    def _smaller_error(first, second):
        """Per element, the pieces ``(slope, offset, err)`` of the linearisation with the smaller error
        (the slope's part stays linear, and can cancel in the layers after; the error cannot)."""
        take = second[2] < first[2]
        return tuple(torch.where(take, b, a) for a, b in zip(first, second))

    def _chord_chain(self, f, df, sign, a_lo, a_hi):
        """``f(a) = m a + h(a)`` with ``m`` the chord's slope, where ``f`` is convex (``sign`` +1) or
        concave (-1) on ``[a_lo, a_hi]``. For any ``m``, ``h`` is then convex (concave): its largest
        (smallest) value is at an end, and the tangent of ``f`` at the centre ``c`` bounds it on the
        other side, ``h(a) >= h(c) - |f'(c) - m| w / 2`` (``<=`` and ``+`` when concave), ``w = a_hi -
        a_lo``. For ``f = k a^2 / 2`` the error is ``k w^2 / 16``, a quarter of the end slope's
        (:meth:`_affine_chain`). Returns ``(slope, offset, err)``, ``f(a) in slope a + offset +- err``;
        elements of ``sign`` 0, or not finite, get an infinite error."""
        w = a_hi - a_lo
        f_lo, f_hi = f(a_lo), f(a_hi)
        slope = torch.where(w > 0, (f_hi - f_lo) / torch.where(w > 0, w, torch.ones_like(w)), df(a_lo))
        c = (a_lo + a_hi) / 2
        ends = torch.stack([f_lo - slope * a_lo, f_hi - slope * a_hi])
        tangent = f(c) - slope * c
        reach = (df(c) - slope).abs() * w / 2
        convex = sign > 0
        top = torch.where(convex, ends.amax(0), tangent + reach)
        bottom = torch.where(convex, tangent - reach, ends.amin(0))
        err = ((top - bottom) / 2).clamp_min(0)
        bad = (sign == 0) | ~torch.isfinite(err) | ~torch.isfinite(slope) | ~torch.isfinite(top + bottom)
        err = torch.where(bad, torch.full_like(err, math.inf), err)
        slope = torch.where(bad, torch.zeros_like(slope), slope)
        h_mid = torch.where(bad, torch.zeros_like(err), (top + bottom) / 2)
        return slope, h_mid, err

    def _affine_chain(self, f, dlo, dhi, lo, hi, a_lo, a_hi):
        """``f(a) = s a + h(a)``: with ``s = d_lo`` ``h`` is non-decreasing on ``[a_lo, a_hi]``,
        with ``s = d_hi`` non-increasing, so ``h`` lies between its values at the ends; the
        slope with the smaller range of ``h`` is kept. Where neither slope is finite: ``f``'s
        interval ``[lo, hi]`` as a constant. Returns ``(slope, offset, err)``, as :meth:`_chord_chain`."""
        f_lo, f_hi = f(a_lo), f(a_hi)
        h_up = (f_hi - dlo * a_hi - (f_lo - dlo * a_lo)) / 2  # s = d_lo: h(u) - h(l) >= 0, halved
        h_down = (f_lo - dhi * a_lo - (f_hi - dhi * a_hi)) / 2  # s = d_hi
        h_up = torch.where(torch.isfinite(dlo), h_up.clamp_min(0), torch.full_like(h_up, math.inf))
        h_down = torch.where(torch.isfinite(dhi), h_down.clamp_min(0), torch.full_like(h_down, math.inf))
        h_up, h_down = torch.nan_to_num(h_up, nan=math.inf), torch.nan_to_num(h_down, nan=math.inf)
        up = h_up <= h_down
        slope = torch.where(up, dlo, dhi)
        slope = torch.where(torch.isfinite(slope), slope, torch.zeros_like(slope))
        h_mid = (f_lo + f_hi - slope * (a_lo + a_hi)) / 2
        err = torch.minimum(h_up, h_down)
        const = ~torch.isfinite(err) | ~torch.isfinite(h_mid)  # f's interval as a constant
        slope = torch.where(const, torch.zeros_like(slope), slope)
        return slope, torch.where(const, (lo + hi) / 2, h_mid), torch.where(const, (hi - lo) / 2, err)

    def _monotone(self, f, df_range, df=None, curvature=None) -> Bound:
        dlo, dhi = df_range(self.lo, self.hi)
        return self._chain(f(self.lo), f(self.hi), f(self.mid), dlo, dhi, f=f, df=df, curvature=curvature)

    def tanh(self) -> Bound:
        df = lambda x: 1 - torch.tanh(x).pow(2)  # noqa: E731
        return self._monotone(torch.tanh, _bell_range(df), df, _inflection_at(0.0))

    def sigmoid(self) -> Bound:
        df = lambda x: torch.sigmoid(x) * (1 - torch.sigmoid(x))  # noqa: E731
        return self._monotone(torch.sigmoid, _bell_range(df), df, _inflection_at(0.0))

    def softplus(self) -> Bound:
        return self._monotone(
            nn.functional.softplus, lambda lo, hi: (torch.sigmoid(lo), torch.sigmoid(hi)), torch.sigmoid, _convex
        )

    def exp(self) -> Bound:
        return self._monotone(torch.exp, lambda lo, hi: (torch.exp(lo), torch.exp(hi)), torch.exp, _convex)

    def relu(self) -> Bound:
        return self.clamp(0.0, math.inf)

    def clamp(self, low: float | torch.Tensor, high: float | torch.Tensor) -> Bound:
        """``y = clamp(a, low, high)``; the derivative is 1 strictly inside, 0 outside, ``[0, 1]`` at a kink."""
        low = torch.as_tensor(low, dtype=self.mid.dtype, device=self.mid.device)
        high = torch.as_tensor(high, dtype=self.mid.dtype, device=self.mid.device)
        inside = (self.lo > low) & (self.hi < high)
        touches = (self.hi >= low) & (self.lo <= high)
        f = lambda x: torch.minimum(torch.maximum(x, low), high)  # noqa: E731
        return self._chain(f(self.lo), f(self.hi), f(self.mid), inside.to(self.mid), touches.to(self.mid), f=f)

    def silu(self) -> Bound:
        """SiLU ``x sigmoid(x)``: decreasing below ``-1.278``, increasing above."""
        f = nn.functional.silu
        lo = torch.minimum(
            torch.minimum(f(self.lo), f(self.hi)), f(self.lo.clamp_min(_SILU_MIN_X).minimum(self.hi)) - _SLACK
        )
        hi = torch.maximum(f(self.lo), f(self.hi))

        pts = [_silu_derivative(self.lo), _silu_derivative(self.hi)]
        for crit in (-_SILU_D_X, _SILU_D_X):
            pts.append(_silu_derivative(torch.minimum(torch.maximum(torch.full_like(self.lo, crit), self.lo), self.hi)))
        ds = torch.stack(pts)
        dlo, dhi = ds.amin(0) - _SLACK, ds.amax(0) + _SLACK
        return self._chain(lo, hi, f(self.mid), dlo, dhi, f=f, df=_silu_derivative, curvature=_silu_curvature)

    def cos(self) -> Bound:
        return self._trig(0.0)

    def sin(self) -> Bound:
        return self._trig(math.pi / 2)

    def _trig(self, phase: float) -> Bound:
        """``cos(a - phase)`` (``phase = pi/2``: ``sin``); derivative ``-sin(a - phase)``."""
        shifted = self - phase
        lo, hi = _cos_range(shifted.lo, shifted.hi)
        slo, shi = _cos_range(shifted.lo - math.pi / 2, shifted.hi - math.pi / 2)  # sin = cos(. - pi/2)
        return shifted._chain(lo, hi, torch.cos(shifted.mid), -shi, -slo, f=torch.cos)

    def sqrt(self) -> Bound:
        """``sqrt(a)`` of ``a >= 0`` (the caller's guarantee; negative parts of the bound clamped to 0);
        unbounded derivative at 0. The ranges, and the affine form, hold on ``a``'s interval clamped."""
        lo, hi = self.lo.clamp_min(0), self.hi.clamp_min(0)
        dlo = 0.5 / torch.sqrt(hi)
        dhi = 0.5 / torch.sqrt(lo)
        finite = self.finite and bool((lo > 0).all())
        mid = torch.sqrt(self.mid.clamp_min(0))
        return self._chain(
            torch.sqrt(lo), torch.sqrt(hi), mid, dlo, dhi, finite, torch.sqrt, (lo, hi), _sqrt_derivative, _concave
        )

    def width(self) -> torch.Tensor:
        return self.hi - self.lo


def _convex(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Convex on every interval (softplus, exp)."""
    return torch.ones_like(lo)


def _concave(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Concave on every interval of its domain (sqrt on ``[0, inf)``)."""
    return -torch.ones_like(lo)


def _inflection_at(x0: float):
    """Convex below ``x0``, concave above (tanh and sigmoid, ``x0 = 0``): ``(l, u) -> +1 / -1 / 0``."""

    def curvature(lo, hi):
        return (hi <= x0).to(lo) - (lo >= x0).to(lo)

    return curvature


def _silu_derivative(x: torch.Tensor) -> torch.Tensor:
    s = torch.sigmoid(x)
    return s * (1 + x * (1 - s))


def _silu_curvature(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """SiLU is convex between its inflections ``+-2.3994`` (the extremes of its derivative) and concave
    outside them; intervals within ``1e-6`` of an inflection get 0 (the constant is known to 1e-12)."""
    gap = 1e-6
    convex = (lo >= -_SILU_D_X + gap) & (hi <= _SILU_D_X - gap)
    concave = (hi <= -_SILU_D_X - gap) | (lo >= _SILU_D_X + gap)
    return convex.to(lo) - concave.to(lo)


def _sqrt_derivative(x: torch.Tensor) -> torch.Tensor:
    return 0.5 / torch.sqrt(x)


def _members(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``x [..., E, I] @ w [E, I, O] -> [..., E, O]``: each member's product, as one batched product."""
    lead = x.shape[:-2]
    e, i = x.shape[-2], x.shape[-1]
    if e == 1:  # one member: a plain product, no copies
        return (x.squeeze(-2) @ w[0]).unsqueeze(-2)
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


_SYMBOL_ELEMENTS = 2**25
"""The most elements of a chain's error symbols ``[rows, symbols, *S]`` held at once (rows are taken
in chunks above it: 256 MiB of float64)."""


def _bound_layers(x: Bound, layers: list) -> Bound:
    """``x`` through a chain of ``("linear", weight, bias)`` and ``("act", fn)`` steps (``fn`` a
    :class:`Bound` method), keeping each activation's linearisation error as a symbol of its own
    until the chain's end (DeepZ, Singh et al. 2018), where they are summed into the output's error.

    Between two activations the errors pass a linear layer with their signs, ``sum_k |sum_j e_j W_jk
    W'_kl|`` instead of ``sum_j e_j sum_k |W_jk| |W'_kl|``; through one layer the two are equal, so
    an activation with fewer than two linear layers after it has its errors summed at once. The chain's affine
    form is ``a0 + ag (z - c) + S eps +- ae`` with ``eps in [-1, 1]^k``; its error ``sum |S| + ae``
    replaces the one summed layer by layer where smaller (both enclose the same values; an element
    whose form is not finite keeps the summed one)."""
    if not (_SYMBOLS[0] and _AFFINE[0]):
        for step in layers:
            x = x.linear(step[1], step[2]) if step[0] == "linear" else step[1](x)
        return x
    linears = [i for i, step in enumerate(layers) if step[0] == "linear"]
    kept = [layers[i][1].shape[-2] for i in linears[:-2]]  # the widths whose errors become symbols
    width = max(layers[i][1].shape[-2] for i in linears)
    per_row = sum(kept) * width * max(1, math.prod(x.mid.shape[1:-1]))
    chunk = max(1, _SYMBOL_ELEMENTS // max(per_row, 1))
    if x.mid.shape[0] > chunk:
        rows = x.mid.shape[0]
        return _cat_rows([_bound_layers(x[i : i + chunk], layers) for i in range(0, rows, chunk)])
    linears_after = [sum(step[0] == "linear" for step in layers[i + 1 :]) for i in range(len(layers))]
    blocks, fresh, ae_ns = [], None, x.ae  # symbol blocks [N, k_i, *P, O]; new ones on the diagonal [N, *P, O]
    for index, step in enumerate(layers):
        if step[0] == "linear":
            _, weight, bias = step
            collapsed = x.linear(weight, bias)
            w = weight.to(x.mid)
            wt = w.T if w.ndim == 2 else w.transpose(1, 2)  # [I, O] or [E, I, O]
            ae_ns = ae_ns @ wt.abs() if w.ndim == 2 else _members(ae_ns, wt.abs())
            blocks = [b @ wt if w.ndim == 2 else _members(b, wt) for b in blocks]
            if fresh is not None:  # diag(err) W = err_j W_j, without the product
                wb = wt if w.ndim == 2 else wt.transpose(0, 1)  # [I, O] or [I, E, O]
                shape = (wb.shape[0], *([1] * (fresh.ndim - 2 - (w.ndim - 2))), *wb.shape[1:])
                blocks.append(fresh.movedim(-1, 1).unsqueeze(-1) * wb.reshape(shape))
                fresh = None
            ae = collapsed.ae
            if blocks:
                tight = ae_ns + sum(torch.linalg.vector_norm(b, 1, dim=1) for b in blocks)
                usable = torch.isfinite(tight) & torch.isfinite(ae)  # an infinite ae: the form was dropped (0 +- inf)
                ae = torch.where(usable, torch.minimum(ae, tight), ae)
            parts = [getattr(collapsed, k) for k in ("lo", "hi", "mid", "jc", "jr", "rad", "finite")]
            x = Bound(*parts, (collapsed.a0, collapsed.ag, ae))
            continue
        out = step[1](x)
        if out is x:  # the identity
            continue
        pieces = out.pieces
        if pieces is None:  # no linearisation to follow: the summed error from here
            blocks, fresh, ae_ns, x = [], None, out.ae, out
            continue
        slope, _, err = pieces
        blocks = [b.mul_(slope.unsqueeze(1)) for b in blocks]  # each block is this chain's own tensor
        ae_ns = slope.abs() * ae_ns
        if linears_after[index] < 2:  # one layer to go (or none): a symbol would gain nothing
            ae_ns = ae_ns + err
        else:
            fresh = err
        bad = ~torch.isfinite(out.ae)  # the form was dropped there (0 +- inf): so are its symbols
        if bool(bad.any()):
            blocks = [torch.where(bad.unsqueeze(1), torch.zeros_like(b), b) for b in blocks]
            fresh = None if fresh is None else torch.where(bad, torch.zeros_like(fresh), fresh)
            ae_ns = torch.where(bad, torch.full_like(ae_ns, math.inf), ae_ns)
        x = out
    return x


def _cat_rows(bounds: list[Bound]) -> Bound:
    """Bounds of consecutive row chunks as one (the inverse of slicing rows)."""
    cat = {
        k: torch.cat([getattr(b, k) for b in bounds]) for k in ("lo", "hi", "mid", "jc", "jr", "rad", "a0", "ag", "ae")
    }
    finite = all(b.finite for b in bounds)
    return Bound(*(cat[k] for k in ("lo", "hi", "mid", "jc", "jr", "rad")), finite, (cat["a0"], cat["ag"], cat["ae"]))


def _chain_steps(module: nn.Sequential) -> list | None:
    """``module``'s layers as :func:`_bound_layers` steps, or None if one is not a linear layer or activation."""
    steps = []
    for layer in module:
        if isinstance(layer, nn.Linear):
            steps.append(("linear", layer.weight.detach(), None if layer.bias is None else layer.bias.detach()))
        elif isinstance(layer, nn.Softplus) and layer.beta == 1:
            steps.append(("act", Bound.softplus))
        elif type(layer) in _ACTIVATIONS:
            steps.append(("act", _ACTIVATIONS[type(layer)]))
        else:
            return None
    return steps if any(step[0] == "linear" for step in steps) else None


def bound_module(module: nn.Module, x: Bound) -> Bound:
    """Propagate ``x`` ``[N, ..., I]`` through ``module``: linear layers, activations, sequences,
    a ``Standardizer``, or an ``EnsembleMLP`` (``x`` ``[N, I]`` -> ``[N, E, O]``, every member).
    A sequence of linear layers and activations, and an ``EnsembleMLP``, go through
    :func:`_bound_layers` (their activations' errors kept as symbols within ``error_symbols(True)``).

    Raises:
        TypeError: naming the module type, for anything else.
    """
    if isinstance(module, nn.Sequential):
        steps = _chain_steps(module)
        if steps is not None:
            return _bound_layers(x, steps)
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
    lo, hi, mid, a0, ae = (t.expand(t.shape[0], num, t.shape[-1]) for t in (h.lo, h.hi, h.mid, h.a0, h.ae))
    jc, jr, ag = (t.expand(t.shape[0], t.shape[1], num, t.shape[-1]) for t in (h.jc, h.jr, h.ag))
    h = Bound(lo, hi, mid, jc, jr, h.rad, h.finite, (a0, ag, ae))
    steps = []
    for i, layer in enumerate(mlp.layers):
        steps.append(("linear", layer.weight.detach().transpose(1, 2), layer.bias.detach()[:, 0, :]))  # [E, O, I]
        if i < len(mlp.layers) - 1:
            steps.append(("act", act))
    return _bound_layers(h, steps)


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

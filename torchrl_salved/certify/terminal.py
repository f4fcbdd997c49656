"""A terminal set: an ellipsoid that a linear feedback keeps, under every bounded disturbance, for ever.

Under a persistent disturbance ``|w_i| <= w_bar_i`` no controller holds the state at a point, and a
held push can keep a gentle one outside ``G`` for ever (:mod:`~torchrl_salved.certify.goal_hold`).
What is true instead is *ultimate boundedness*: the loop enters a set and never leaves it. A
terminal set is such a set for a linear feedback ``u = K (x - x*)`` (a
:class:`~torchrl_salved.certify.closed_loop.LinearFeedback`):

    ``E = {x : (x - x*)^T P (x - x*) <= c}``,  ``P = C^T C`` positive definite.

**Theorem** (:func:`invariant_ellipsoid`, closed form; ``System.linear``: ``x+ = A x + B clip(u,
u_lo, u_hi) + w`` exactly, with ``A x* = x*``). Let ``A_cl = A + B K``, ``lambda = ||C A_cl
C^-1||_2``, ``omega = max_{|w_i| <= w_bar_i} ||C w||`` and ``s* = omega / (1 - lambda)``. If

1. ``c <= c_sat = min_i u_max_i^2 / (k_i P^-1 k_i^T)``, ``u_max_i = min(u_hi_i, -u_lo_i)``, and
2. ``lambda < 1`` and ``sqrt(c) >= s*``,

then from every ``x`` of ``E`` and every admissible ``w``, ``x+`` lies in ``E``. Proof: for ``e = x -
x*`` in ``E``, ``|k_i e| <= sqrt(e^T P e) sqrt(k_i P^-1 k_i^T) <= u_max_i`` (Cauchy-Schwarz in the
metric ``P``), so no action is clipped and ``e+ = A_cl e + w`` (``A x* = x*``); then ``||C e+|| <=
||C A_cl C^-1|| ||C e|| + ||C w|| <= lambda sqrt(c) + omega <= sqrt(c)``. ``omega`` is a maximum of
a convex function over a box, attained at a corner: the ``2^D`` corners are enumerated. Moreover,
with ``s_t = ||C e_t||``, ``s_{t+1} <= lambda s_t + omega``, so ``s_t - s* <= lambda^t (s_0 - s*)``:
every level ``c' > s*^2`` is entered within :meth:`TerminalSet.steps_to` steps and kept (each
``{.. <= c'}`` with ``s*^2 <= c' <= c`` is itself invariant). ``E`` must also lie in ``B`` (its
bounding box, exact: half-widths ``sqrt(c (P^-1)_jj)``) and hold no unsafe state (branch and bound on
that box with ``System.unsafe``, boxes outside ``E`` dropped).

**Past saturation** (``auxiliary = alpha < 1``; Hu and Lin's convex hull of saturated feedback, 2001).
For an auxiliary gain ``H = alpha K`` and each state with ``|h_i e| <= u_max_i``, every clipped action
lies between ``k_i e`` and ``h_i e``: if ``k_i e > u_hi_i`` then ``clip = u_hi_i`` lies in ``[h_i e,
k_i e]`` (``h_i e <= u_max_i <= u_hi_i``), and the same below. So ``clip(K e) = (D_theta K + (I -
D_theta) H) e`` with ``D_theta = diag(theta)``, ``theta in [0, 1]^m``, and ``e+ = M(theta) e + w`` with
``M`` affine in ``theta``: ``M(theta)`` is a convex combination of the ``2^m`` vertex matrices ``A + B
(D K + (I - D) H)``, ``D`` diagonal with entries 0 or 1, and ``||C M(theta) C^-1||`` is at most their
largest norm (a norm is convex). The theorem holds with ``lambda`` that largest norm (all ``2^m``
vertices are enumerated) and ``c_sat = min_i u_max_i^2 / (h_i P^-1 h_i^T) = c_sat(K) / alpha^2``:
``E`` may reach ``1 / alpha`` times further than ``K``'s linear region, where ``K`` clips. ``alpha =
1`` is the theorem above (every vertex is ``A_cl``).

Without ``System.linear`` (or with ``method="bounds"``) the invariance is proven by branch and bound
on the System's own bound functions (:func:`~torchrl_salved.certify.exact.closed_loop_bounds`, which
clip as the dynamics do): every box of ``E``'s bounding box times ``[-w_bar, w_bar]`` that meets
``E`` is split until the upper bound of ``(x+ - x*)^T P (x+ - x*)`` is ``<= c`` (proven), or a
box's centre in ``E`` with a corner disturbance has a successor outside ``E`` (refuted, a real
state), or the budget is spent (unknown). It needs ``c`` above the smallest invariant level by a
margin (boxes straddling ``E``'s rim hold states just outside ``E``).

Composition (:func:`~torchrl_salved.certify.tube.reach_tube` with :meth:`TerminalSet.as_goal` as its
``G``): a start tube proven to reach ``E``, and ``E`` proven invariant and safe, give the switched
controller (:class:`SwitchedPolicy`: ``pi_w`` outside ``E``, ``K`` inside) this statement: from every
start and under every disturbance sequence within ``w_bar``, the loop stays in ``B``, never meets an
unsafe state, enters ``E`` within the tube's steps (with ``V`` falling by ``w_m`` per step before,
if asked), and from then on stays in ``E`` and enters every level ``c' > s*^2`` within
``steps_to(c')`` more steps. It is not the recurrence to ``G``: ``E`` may be larger than ``G``.

Assumptions: the System's dynamics and disturbance model; float64 linear algebra (Cholesky,
spectral norm, inverse) within :data:`RELATIVE_SLACK` of the exact values, which the closed form
takes off its margins; the controller inside ``E`` is exactly ``K (x - x*)`` with the
``LinearFeedback``'s gain (float32 values, used exactly).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field, replace
from functools import cached_property

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_salved.certify.closed_loop import LinearFeedback, held_trajectories, witness_actions
from torchrl_salved.certify.exact import _split, closed_loop_bounds
from torchrl_salved.certify.quadratic import QuadraticValue, discrete_lyapunov
from torchrl_salved.certify.systems import System
from torchrl_salved.envs.teacher import lqr_gains
from torchrl_salved.validation import check_choice, check_finite, check_int

__all__ = [
    "PAST_SATURATION",
    "RELATIVE_SLACK",
    "SwitchedPolicy",
    "TOWARDS_DEPTH",
    "TerminalSet",
    "design_past_saturation",
    "design_terminal_set",
    "invariant_ellipsoid",
]

RELATIVE_SLACK = 1e-9
"""The closed form's conditions must hold with this relative slack (float64 rounding is ~1e-15 here)."""

METHODS = ("auto", "closed form", "bounds")
"""How :func:`invariant_ellipsoid` proves the invariance: the closed form where the System is linear
(``"auto"``), the closed form only, or branch and bound on the System's bound functions."""


_PLAIN_FIELDS = (
    "level",
    "contraction",
    "push",
    "saturation_level",
    "invariant",
    "by",
    "safe",
    "reason",
    "boxes",
    "seconds",
)
"""The fields of :class:`TerminalSet` a report holds as they are (no tensors)."""


@dataclass
class TerminalSet:
    """An ellipsoid ``E = {(x - x*)^T P (x - x*) <= c}`` and what :func:`invariant_ellipsoid` proved of it.

    Attributes:
        p (Tensor): ``[D, D]`` ``P``. centre (Tensor): ``[D]`` ``x*``. level (float): ``c``.
        gain (Tensor): ``[D_act, D]`` ``K`` (float64 copy of the feedback's gain).
        disturbance (Tensor): ``[D]`` ``w_bar``.
        contraction (float): ``lambda = ||C A_cl C^-1||_2``, past saturation the largest over the vertex
            matrices (nan without ``System.linear``).
        push (float): ``omega = max_w ||C w||``.
        saturation_level (float): ``c_sat`` of the auxiliary gain ``auxiliary * K`` (nan without ``System.linear``).
        invariant (str): ``"proven"``, ``"refuted"`` or ``"unknown"``; by (str): ``"closed form"`` or ``"bounds"``.
        safe (str): ``E`` lies in ``B`` and holds no unsafe state: ``"proven"``, ``"refuted"`` or ``"unknown"``.
        reason (str or None): why a part is not proven.
        counterexample (Tensor or None): ``[D]`` a state of ``E`` whose successor leaves it, with
            ``counterexample_disturbance`` ``[D]``. unsafe_state (Tensor or None): ``[D]`` an unsafe state of ``E``.
        boxes (int): boxes bounded (branch and bound). seconds (float): wall time.
        assumptions (list of str): what the proof assumes.
        design (dict): how :func:`design_terminal_set` found it (``cost``, ``gamma``, ``base``); empty otherwise.
        auxiliary (float): ``alpha`` of the auxiliary gain ``H = alpha K`` of the closed form (1: ``K``'s
            linear region; below 1, past saturation: the module docstring).
    """

    p: torch.Tensor
    centre: torch.Tensor
    level: float
    gain: torch.Tensor
    disturbance: torch.Tensor
    contraction: float
    push: float
    saturation_level: float
    invariant: str
    by: str
    safe: str
    reason: str | None = None
    counterexample: torch.Tensor | None = None
    counterexample_disturbance: torch.Tensor | None = None
    unsafe_state: torch.Tensor | None = None
    boxes: int = 0
    seconds: float = 0.0
    assumptions: list[str] = field(default_factory=list)
    design: dict = field(default_factory=dict)
    auxiliary: float = 1.0

    @property
    def proven(self) -> bool:
        """``E`` is proven invariant under the feedback and proven safe."""
        return self.invariant == "proven" and self.safe == "proven"

    @property
    def ultimate_level(self) -> float:
        """``s*^2``: every level above it is entered and kept (closed form; nan without it)."""
        if not self.contraction < 1:
            return math.nan
        return (self.push / (1 - self.contraction)) ** 2

    @cached_property
    def quadratic(self) -> QuadraticValue:
        """``(x - x*)^T P (x - x*)`` as a :class:`QuadraticValue` (built once)."""
        return QuadraticValue(self.p, self.centre)

    def values(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - x*)^T P (x - x*)`` at ``x`` ``[*M, D]``: ``[*M]`` (float64)."""
        return self.quadratic.to(x.device)(x).squeeze(-1)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` ``[*M, D]`` lies in ``E``: bool ``[*M]``."""
        return self.values(x) <= self.level

    def box_test(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(inside, outside)`` ``[N]`` of boxes ``[N, D]``: every state in ``E`` (the convex form's
        maximum over a box is at a corner: all ``2^D`` are tried) / none (a sound lower bound)."""
        return _box_inside(self.p, self.centre, self.level, lo, hi), _box_outside(
            self.p, self.centre, self.level, lo, hi
        )

    def bounding_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``E``'s bounding box ``(low, high)`` ``[D]``: ``x* -+ sqrt(c (P^-1)_jj)``."""
        half = (self.level * torch.linalg.inv(self.p).diagonal()).sqrt()
        return self.centre - half, self.centre + half

    def radii(self) -> tuple[float, float]:
        """The smallest and largest semi-axis of ``E``, ``sqrt(c / eig(P))``."""
        eig = torch.linalg.eigvalsh(self.p)
        return math.sqrt(self.level / float(eig.max())), math.sqrt(self.level / float(eig.min()))

    def ultimate_radii(self) -> tuple[float, float]:
        """The semi-axes of ``{.. <= ultimate_level}``: the set every trajectory from ``E`` approaches (nan without the closed form)."""
        scale = math.sqrt(self.ultimate_level / self.level) if self.ultimate_level >= 0 else math.nan
        small, large = self.radii()
        return small * scale, large * scale

    def steps_to(self, level: float) -> int:
        """Steps within which every trajectory from ``E`` enters ``{.. <= level}`` (closed form:
        ``s_t - s* <= lambda^t (sqrt(c) - s*)``); needs ``level > ultimate_level``."""
        s_star = math.sqrt(self.ultimate_level)  # nan without a contraction: refused below
        if not level > self.ultimate_level:
            raise ValueError(
                f"TerminalSet.steps_to: level must exceed the ultimate level {self.ultimate_level:.6g}, got {level}"
            )
        if level >= self.level:
            return 0
        ratio = (math.sqrt(level) - s_star) / (math.sqrt(self.level) - s_star)
        return max(0, math.ceil(math.log(ratio) / math.log(self.contraction))) if self.contraction > 0 else 1

    def feedback(self) -> LinearFeedback:
        """The feedback the proof is about, ``u = K (x - x*)``."""
        return LinearFeedback(self.gain.float(), goal=self.centre.float())

    def as_goal(self, system: System) -> System:
        """``system`` with ``E`` as its goal (a tube to it reaches the terminal set; "G" in its reports is
        ``E``); its goal box ``E``'s bounding box, its name marked."""
        return replace(
            system, name=f"{system.name}, G = terminal set", goal=self.box_test, goal_box=self.bounding_box()
        )

    @classmethod
    def from_report(cls, report: dict) -> TerminalSet:
        """The set a :meth:`report` describes (float64 tensors; what was proven is as reported, not re-proven)."""
        tensors = {k: torch.tensor(report[k], dtype=torch.float64) for k in ("p", "centre", "gain", "disturbance")}
        for k in ("counterexample", "counterexample_disturbance", "unsafe_state"):
            tensors[k] = None if report.get(k) is None else torch.tensor(report[k], dtype=torch.float64)
        return cls(
            **tensors,
            **{k: report[k] for k in _PLAIN_FIELDS},
            assumptions=list(report.get("assumptions", [])),
            design=dict(report.get("design", {})),
            auxiliary=float(report.get("auxiliary", 1.0)),  # reports before the form past saturation: 1
        )

    def report(self) -> dict:
        """As JSON (tensors as lists)."""
        out = {k: getattr(self, k) for k in (*_PLAIN_FIELDS, "auxiliary")}
        out.update(
            proven=self.proven,
            ultimate_level=self.ultimate_level,
            radii=list(self.radii()),
            ultimate_radii=list(self.ultimate_radii()),
            p=self.p.tolist(),
            centre=self.centre.tolist(),
            gain=self.gain.tolist(),
            disturbance=self.disturbance.tolist(),
            assumptions=list(self.assumptions),
            design=dict(self.design),
        )
        for k in ("counterexample", "counterexample_disturbance", "unsafe_state"):
            value = getattr(self, k)
            out[k] = None if value is None else value.tolist()
        return out


def _corners(d: int) -> torch.Tensor:
    return torch.tensor(list(itertools.product((-1.0, 1.0), repeat=d)), dtype=torch.float64)


def _interval_form(p, centre, lo, hi):
    """Sound bounds ``(low, high)`` ``[N]`` of ``(x - x*)^T P (x - x*)`` over boxes ``[N, D]``: ``C e``
    lies in ``C m -+ |C| r`` (``P = C^T C``); the squared norm lies between the squared distances of
    those intervals from 0 and their squared reach. NaN or infinite boxes give NaN or infinite bounds,
    which decide nothing."""
    factor = torch.linalg.cholesky(p).T.to(lo)
    mid, rad = (lo + hi) / 2 - centre.to(lo), (hi - lo) / 2
    c_mid, c_rad = mid @ factor.T, rad @ factor.abs().T
    low = (c_mid.abs() - c_rad).clamp(min=0).pow(2).sum(-1)
    return low, (c_mid.abs() + c_rad).pow(2).sum(-1)


def _box_inside(p, centre, level, lo, hi):
    d = lo.shape[-1]
    if d > 16:  # too many corners: the interval bound, sound and looser
        return _interval_form(p, centre, lo, hi)[1] <= level
    mid, rad = (lo + hi) / 2 - centre, (hi - lo) / 2
    worst = torch.zeros(lo.shape[0], dtype=torch.float64, device=lo.device)
    for s in _corners(d).to(lo.device):  # 2^D corners of every box at once
        e = mid + rad * s
        worst = torch.maximum(worst, torch.einsum("ni,ij,nj->n", e, p, e))
    return worst <= level


def _box_outside(p, centre, level, lo, hi):
    return _interval_form(p, centre, lo, hi)[0] > level


def _unsafe_free(system: System, p, centre, level, max_boxes: int):
    """``E`` lies in ``B`` and meets no unsafe state: ``(status, reason, state, boxes)``."""
    half = (level * torch.linalg.inv(p).diagonal()).sqrt()
    lo, hi = centre - half, centre + half
    if bool((lo < system.low).any() or (hi > system.high).any()):
        return "refuted", "E's bounding box leaves the box B", None, 0
    stack, boxes = [(lo[None], hi[None])], 0
    while stack:
        blo, bhi = stack.pop()
        boxes += blo.shape[0]
        keep = ~_box_outside(p, centre, level, blo, bhi) & ~system.unsafe(blo, bhi)[1]
        if not bool(keep.any()):
            continue
        blo, bhi = blo[keep], bhi[keep]
        mid = (blo + bhi) / 2
        bad = system.unsafe(mid, mid)[0] & (QuadraticValue(p, centre)(mid).squeeze(-1) <= level)
        if bool(bad.any()):
            return "refuted", "an unsafe state in E", mid[bad][0], boxes
        if boxes >= max_boxes:
            return "unknown", f"the unsafe set's boxes spent ({boxes})", None, boxes
        stack.append(_split(blo, bhi, bhi - blo, blo.shape[1]))
    return "proven", None, None, boxes


def _check_inputs(system: System, gain: torch.Tensor, p: torch.Tensor, centre: torch.Tensor):
    d = system.dim
    if p.shape != (d, d) or not torch.allclose(p, p.T) or not bool(torch.isfinite(p).all()):
        raise ValueError(f"invariant_ellipsoid: p must be a finite symmetric [{d}, {d}] matrix, got {tuple(p.shape)}")
    if bool((torch.linalg.eigvalsh(p) <= 0).any()):
        raise ValueError("invariant_ellipsoid: p must be positive definite")
    if gain.ndim != 2 or gain.shape[1] != d or not bool(torch.isfinite(gain).all()):
        raise ValueError(
            f"invariant_ellipsoid: the feedback's gain must be a finite [D_act, {d}] matrix, got {tuple(gain.shape)}"
        )
    if centre.shape != (d,) or not bool(torch.isfinite(centre).all()):
        raise ValueError(
            f"invariant_ellipsoid: the feedback's goal must be a finite [{d}] vector, got {tuple(centre.shape)}"
        )
    if system.observe_points is not None and system.observe_points(centre[None]).shape[-1] != d:
        raise ValueError(
            f"invariant_ellipsoid: the feedback reads the certificate's coordinates, but {system.name!r} observes "
            "other quantities (a terminal set needs observations equal to coordinates, as Pointbot's)"
        )


def closed_form_terms(
    system: System, gain: torch.Tensor, p: torch.Tensor, auxiliary: float = 1.0
) -> tuple[float, float, float]:
    """``(lambda, omega, c_sat)`` of the closed form (module docstring) for ``System.linear``, with the
    auxiliary gain ``H = auxiliary * K`` (1: ``K`` itself; below 1, the form past saturation)."""
    a, b, u_lo, u_hi = (t.double() for t in system.linear)
    c = torch.linalg.cholesky(p).T  # P = C^T C
    m = gain.shape[0]
    vertices = torch.tensor(list(itertools.product((0.0, 1.0), repeat=m)), dtype=torch.float64)  # [2^m, m]
    scales = vertices + (1 - vertices) * auxiliary  # the gain's row i scaled by 1 (K) or alpha (H)
    a_cl = a + b @ (scales.unsqueeze(-1) * gain)  # [2^m, D, D]: the vertex matrices
    lam = float(torch.linalg.matrix_norm(c @ a_cl @ torch.linalg.inv(c), 2).max())
    omega = float((_corners(system.dim) * system.disturbance @ c.T).norm(dim=-1).max())
    u_max = torch.minimum(u_hi, -u_lo)
    if bool((u_max <= 0).any()):
        raise ValueError("invariant_ellipsoid: System.linear's action box must hold 0 inside")
    reach = torch.einsum("ij,jk,ik->i", gain, torch.linalg.inv(p), gain) * auxiliary**2
    c_sat = float((u_max**2 / reach.clamp(min=1e-300)).min())
    return lam, omega, c_sat


def box_level(system: System, p: torch.Tensor, centre: torch.Tensor) -> float:
    """The largest ``c`` whose ellipsoid's bounding box lies in ``B`` (0 if ``x*`` is outside ``B``)."""
    room = torch.minimum(centre - system.low, system.high - centre)
    if bool((room < 0).any()):
        return 0.0
    return float((room**2 / torch.linalg.inv(p).diagonal()).min())


@torch.no_grad()
def invariant_ellipsoid(
    system: System,
    feedback: LinearFeedback,
    p: torch.Tensor,
    level: float | None = None,
    *,
    method: str = "auto",
    max_boxes: int = 200_000,
    batch_size: int = 8192,
    auxiliary: float = 1.0,
) -> TerminalSet:
    """Prove that ``E = {(x - x*)^T P (x - x*) <= c}`` is invariant under ``feedback`` and safe (module docstring).

    Args:
        system (System): the dynamics, ``B``, ``w_bar`` and the unsafe set (``System.linear`` for the closed form).
        feedback (LinearFeedback): ``u = K (x - x*)``; ``x* = feedback.goal``.
        p (Tensor): ``[D, D]`` symmetric positive definite.
        level (float, optional): ``c``. Default: the largest the closed form allows, ``min(c_sat,
            the largest c with E in B)`` less :data:`RELATIVE_SLACK` (needs ``System.linear``).
        auxiliary (float): ``alpha`` in ``(0, 1]``, the closed form's auxiliary gain ``alpha K`` (module
            docstring: below 1 the proof holds past ``K``'s saturation, with every vertex's contraction).
            Default 1 (``K``'s linear region). The bounds do not use it.
        method (str): :data:`METHODS`. Default ``"auto"``.
        max_boxes (int): budget of the branch and bound (the invariance, and the unsafe set's).
        batch_size (int): boxes bounded together.

    Returns:
        TerminalSet (``proven`` where both the invariance and the safety are proven).

    Raises:
        ValueError: for a malformed ``p`` or gain, an unknown ``method``, ``method="closed form"``
            or ``level=None`` without ``System.linear``, or a centre that is not an equilibrium.
    """
    check_choice("invariant_ellipsoid", "method", method, METHODS)
    check_int("invariant_ellipsoid", "max_boxes", max_boxes)
    check_int("invariant_ellipsoid", "batch_size", batch_size)
    auxiliary = check_finite("invariant_ellipsoid", "auxiliary", auxiliary, minimum=0, strict=True)
    if auxiliary > 1:
        raise ValueError(f"invariant_ellipsoid: auxiliary must lie in (0, 1], got {auxiliary}")
    start = time.perf_counter()
    p = torch.as_tensor(p, dtype=torch.float64)
    p = (p + p.T) / 2
    gain = feedback.gain.detach().double().cpu()
    centre = feedback.goal.detach().double().cpu()
    _check_inputs(system, gain, p, centre)
    linear = getattr(system, "linear", None)
    if method == "auto":
        method = "closed form" if linear is not None else "bounds"
    if method == "bounds" and auxiliary != 1:
        raise ValueError("invariant_ellipsoid: auxiliary is the closed form's; the bounds clip as the dynamics do")
    if linear is None and (method == "closed form" or level is None):
        raise ValueError(
            "invariant_ellipsoid: the closed form (and the default level) needs System.linear; "
            "give level= and method='bounds'"
        )
    lam = omega = c_sat = math.nan
    if linear is not None:
        a = linear[0].double()
        if not torch.allclose(a @ centre, centre, atol=1e-12, rtol=0):
            raise ValueError("invariant_ellipsoid: the feedback's goal x* must satisfy A x* = x* (an equilibrium)")
        lam, omega, c_sat = closed_form_terms(system, gain, p, auxiliary)
    if level is None:  # the largest the closed form allows, less its slack
        level = min(c_sat, box_level(system, p, centre)) / (1 + 2 * RELATIVE_SLACK)
    check_finite("invariant_ellipsoid", "level", level, minimum=0, strict=True)
    assumptions = [*system.assumptions]
    if method == "closed form":
        invariant, reason, cex, cex_w, boxes = _closed_form(lam, omega, c_sat, level, auxiliary)
        assumptions.append(
            f"float64 linear algebra within a relative {RELATIVE_SLACK:g} of exact (taken off the margins)"
        )
        if auxiliary < 1:
            assumptions.append(
                f"past saturation: clip(K e) lies between K e and {auxiliary:g} K e on E (Hu and Lin's convex hull), "
                f"so lambda is the largest of the {2 ** gain.shape[0]} vertex matrices' contractions"
            )
    else:
        invariant, reason, cex, cex_w, boxes = _bounds_invariance(
            system, feedback, p, centre, level, max_boxes, batch_size
        )
        assumptions.append("the bounds of certify.bounds (float64, real arithmetic)")
    safe, safe_reason, unsafe_state, safe_boxes = _unsafe_free(system, p, centre, level, max_boxes)
    reason = "; ".join(r for r in (reason, safe_reason) if r) or None
    return TerminalSet(
        p=p,
        centre=centre,
        level=float(level),
        gain=gain,
        disturbance=system.disturbance.double().clone(),
        contraction=lam,
        push=omega,
        saturation_level=c_sat,
        invariant=invariant,
        by=method,
        safe=safe,
        reason=reason,
        counterexample=cex,
        counterexample_disturbance=cex_w,
        unsafe_state=unsafe_state,
        boxes=boxes + safe_boxes,
        seconds=time.perf_counter() - start,
        assumptions=assumptions,
        auxiliary=float(auxiliary),
    )


def _closed_form(lam, omega, c_sat, level, auxiliary=1.0):
    """The closed form's verdict: ``("proven" | "unknown", reason, None, None, 0)`` (it only proves)."""
    slack = 1 + RELATIVE_SLACK
    if level * slack > c_sat:
        gain = "the gain" if auxiliary == 1 else f"the auxiliary gain {auxiliary:g} K"
        return "unknown", f"{gain} saturates in E: c = {level:.6g} > c_sat = {c_sat:.6g}", None, None, 0
    if not lam * slack < 1:
        vertices = "" if auxiliary == 1 else " (the largest over the vertex matrices)"
        return "unknown", f"no contraction in P's metric: lambda = {lam:.6g} >= 1{vertices}", None, None, 0
    if (lam * math.sqrt(level) + omega) * slack > math.sqrt(level):
        need = (omega / (1 - lam)) ** 2
        return (
            "unknown",
            f"the push outweighs the contraction: c = {level:.6g} < (omega / (1 - lambda))^2 = {need:.6g}",
            None,
            None,
            0,
        )
    return "proven", None, None, None, 0


def _bounds_invariance(system, feedback, p, centre, level, max_boxes, batch_size):
    """Branch and bound over ``E``'s box times ``[-w_bar, w_bar]``: ``(status, reason, x, w, boxes)``."""
    d = system.dim
    value = QuadraticValue(p, centre)
    half = (level * torch.linalg.inv(p).diagonal()).sqrt()
    wbar = system.disturbance.double()
    lo = torch.cat([centre - half, -wbar])[None]
    hi = torch.cat([centre + half, wbar])[None]
    floor = half * 1e-6
    stack, boxes = [(lo, hi)], 0
    while stack:
        blo, bhi = stack.pop()
        if blo.shape[0] > batch_size:
            stack.extend([(blo[batch_size:], bhi[batch_size:]), (blo[:batch_size], bhi[:batch_size])])
            continue
        boxes += blo.shape[0]
        v_x, x_next, v_next = closed_loop_bounds(system, value, feedback, blo, bhi)
        meets = v_x.lo <= level
        settled = ~meets | (v_next.hi.amax(-1) <= level)
        if bool(settled.all()):
            continue
        blo, bhi, v_next = blo[~settled], bhi[~settled], v_next[~settled]
        found = _escape(system, feedback, value, blo, bhi, level)
        if found is not None:
            x, w, v_plus = found
            return (
                "refuted",
                f"a state of E whose successor leaves E: V_P(x+) = {v_plus:.6g} > c = {level:.6g}",
                x,
                w,
                boxes,
            )
        if boxes >= max_boxes:
            return "unknown", f"the box budget is spent ({boxes} boxes)", None, None, boxes
        if not bool(((bhi - blo)[:, :d] / 2 > floor).any(-1).all()):
            return (
                "unknown",
                "the smallest box was reached unsettled (is c above the smallest invariant level?)",
                None,
                None,
                boxes,
            )
        score = torch.nan_to_num(v_next.jc.abs() + v_next.jr, nan=math.inf, posinf=1e300)
        score = (bhi - blo) / 2 * score[torch.arange(blo.shape[0]), :, v_next.hi.argmax(-1)]
        stack.append(_split(blo, bhi, score, 2 * d if bool((wbar > 0).any()) else d))
    return "proven", None, None, None, boxes


def _escape(system, feedback, value, blo, bhi, level):
    """A box centre in ``E`` whose successor, under ``w = 0`` or the corner of ``w`` that pushes it
    furthest in ``P``'s metric, leaves ``E``: ``(x, w, V_P(x+))`` or None."""
    d = system.dim
    if system.step_points is None:
        return None
    x = (blo[:, :d] + bhi[:, :d]) / 2
    x = x[value(x).squeeze(-1) <= level]
    if x.shape[0] == 0:
        return None
    u = witness_actions(feedback, system.observe_points(x) if system.observe_points else x)
    nominal = system.step_points(x, u, torch.zeros_like(x))
    push = torch.sign((nominal - value.goal) @ value.p) * system.disturbance.double()
    for w in (torch.zeros_like(x), push):
        v_plus = value(nominal + w).squeeze(-1)
        bad = v_plus > level
        if bool(bad.any()):
            i = int(bad.nonzero()[0, 0])
            return x[i].clone(), w[i].clone(), float(v_plus[i])
    return None


def design_terminal_set(
    system: System,
    *,
    costs=(1.0, 3.0, 10.0, 30.0, 100.0, 300.0),
    shapes: int = 40,
    centre: torch.Tensor | None = None,
    auxiliaries=(1.0,),
    towards: torch.Tensor | None = None,
    depth: float = 0.5,
) -> TerminalSet | None:
    """The best proven terminal set among a family (needs ``System.linear``).

    For each action cost ``r`` in ``costs``: the stationary LQR gain ``K`` of ``(A, B)`` with ``Q =
    I``, ``R = r I``; for each auxiliary scale ``alpha`` in ``auxiliaries`` (the closed form's
    auxiliary gain ``alpha K``; 1: ``K``'s linear region, below 1: past saturation) and each base gain
    ``beta K``, ``beta`` in ``{alpha, (1 + alpha) / 2, 1}`` (one for ``alpha = 1``); for ``shapes``
    contraction rates ``gamma`` spread over ``(rho(A + B beta K), 1)``: ``P`` with ``P = (A_b /
    gamma)^T P (A_b / gamma) + I``, ``A_b = A + B beta K``; the level the largest the closed form allows
    in ``B``. The best is the one with the largest smallest semi-axis or, with ``towards``, the one
    that holds a state of that trajectory earliest. Each candidate is proven or not by
    :func:`invariant_ellipsoid`; none of the search is part of a proof.

    Args:
        system (System): with ``linear``.
        costs (sequence of float): the LQR action costs ``r``. shapes (int): ``gamma`` values per cost.
        centre (Tensor, optional): ``x*`` ``[D]``. Default the origin.
        auxiliaries (sequence of float): the scales ``alpha`` in ``(0, 1]``. Default ``(1.0,)``: ``E``
            inside ``K``'s linear region (as before the form past saturation).
        towards (Tensor, optional): ``[T, D]`` states of a trajectory that should end in ``E`` (e.g. the
            witness's from a start, :func:`~torchrl_salved.certify.closed_loop.held_trajectories`),
            or ``[S, T, D]``, one per start: the candidate whose ``{.. <= depth c}`` holds a state of
            each at the smallest index (the latest over the trajectories) wins (ties: the larger
            smallest semi-axis).
        depth (float): in ``(0, 1]``, how deep inside ``E`` a state of ``towards`` must lie (room for
            the tube's spread around it). Default 0.5.

    Returns:
        TerminalSet, or None where no candidate is proven. Its ``design``: ``cost``, ``gamma``, ``base``
        (``beta``) and, with ``towards``, ``entry`` (that index).
    """
    if getattr(system, "linear", None) is None:
        raise ValueError("design_terminal_set: needs System.linear (x+ = A x + B clip(u) + w)")
    check_int("design_terminal_set", "shapes", shapes)
    costs = [check_finite("design_terminal_set", "costs", r, minimum=0, strict=True) for r in costs]
    auxiliaries = [check_finite("design_terminal_set", "auxiliaries", x, minimum=0, strict=True) for x in auxiliaries]
    if not auxiliaries or max(auxiliaries) > 1:
        raise ValueError(f"design_terminal_set: auxiliaries must be scales in (0, 1], got {auxiliaries}")
    depth = check_finite("design_terminal_set", "depth", depth, minimum=0, strict=True)
    if depth > 1:
        raise ValueError(f"design_terminal_set: depth must lie in (0, 1], got {depth}")
    a, b = system.linear[0].double(), system.linear[1].double()
    d, m = b.shape
    centre = torch.zeros(d, dtype=torch.float64) if centre is None else torch.as_tensor(centre, dtype=torch.float64)
    if towards is not None:
        towards = torch.as_tensor(towards, dtype=torch.float64)
        if towards.ndim not in (2, 3) or towards.shape[-1] != d or not bool(torch.isfinite(towards).all()):
            raise ValueError(
                f"design_terminal_set: towards must be finite states [T, {d}] or [S, T, {d}], got {tuple(towards.shape)}"
            )
    eye = torch.eye(d, dtype=torch.float64)
    best, best_key = None, None
    for r in costs:
        gain = lqr_gains(a, b, eye, r * torch.eye(m, dtype=torch.float64), 1000)[0]
        feedback = LinearFeedback(gain.float(), goal=centre.float())
        k = feedback.gain.double()
        for alpha in auxiliaries:
            for beta in sorted({alpha, (1 + alpha) / 2, 1.0}):
                a_b = a + b @ (beta * k)
                rho = float(torch.linalg.eigvals(a_b).abs().max())
                if not rho < 1:
                    continue
                gammas = torch.linspace(rho + (1 - rho) / (2 * shapes), 1 - (1 - rho) / (2 * shapes), shapes)
                for gamma in gammas.tolist():
                    p = discrete_lyapunov(a_b / gamma, eye)
                    lam, omega, c_sat = closed_form_terms(system, k, p, alpha)
                    level = min(c_sat, box_level(system, p, centre)) / (1 + 2 * RELATIVE_SLACK)
                    if not (lam < 1 and level > 0 and math.sqrt(level) * (1 - lam) >= omega * (1 + RELATIVE_SLACK)):
                        continue
                    radius = math.sqrt(level / float(torch.linalg.eigvalsh(p).max()))
                    entry = None if towards is None else _entry(towards, p, centre, depth * level)
                    key = (-radius,) if towards is None else (entry, -radius)
                    if best_key is not None and key >= best_key:
                        continue
                    candidate = invariant_ellipsoid(system, feedback, p, level, auxiliary=alpha)
                    if candidate.proven:
                        candidate.design = {"cost": r, "gamma": gamma, "base": beta}
                        if entry is not None:
                            candidate.design["entry"] = entry
                        best, best_key = candidate, key
    return best


PAST_SATURATION = (1.0, 0.7, 0.5, 0.3, 0.2, 0.1)
"""The auxiliary scales ``alpha`` :func:`design_past_saturation` searches (``design_terminal_set``'s ``auxiliaries``)."""

TOWARDS_DEPTH = 0.5
""":func:`design_past_saturation`'s ``depth``: how deep in ``E`` (a share of its level) each trajectory must lie."""


def design_past_saturation(
    system: System,
    policy: nn.Module,
    starts: torch.Tensor,
    steps: int,
    *,
    held: bool = True,
    depth: float = TOWARDS_DEPTH,
    **design,
) -> TerminalSet | None:
    """:func:`design_terminal_set` past saturation (:data:`PAST_SATURATION`) towards the witness's
    trajectories from ``starts`` ``[S, D]``, ``steps`` steps each
    (:func:`~torchrl_salved.certify.closed_loop.held_trajectories`: the nominal loop and, with
    ``held``, each corner push of ``|w_i| <= w_bar_i`` held; without, the nominal loop only).
    ``design``: more of :func:`design_terminal_set`'s options (``costs``, ``shapes``, ``centre``)."""
    pushes = None if held else torch.zeros(1, system.dim, dtype=torch.float64)
    starts = torch.as_tensor(starts, dtype=torch.float64)
    paths = torch.cat([held_trajectories(system, policy, x0, steps, pushes) for x0 in starts])
    return design_terminal_set(system, auxiliaries=PAST_SATURATION, towards=paths, depth=depth, **design)


def _entry(states: torch.Tensor, p: torch.Tensor, centre: torch.Tensor, level: float) -> int:
    """The first index of each trajectory of ``states`` ``[*S, T, D]`` in ``{(x - x*)^T P (x - x*) <= level}``
    (``T`` if none), the latest over the trajectories."""
    e = states - centre
    inside = torch.einsum("...i,ij,...j->...", e, p, e) <= level  # [*S, T]
    steps = states.shape[-2]
    first = torch.where(inside.any(-1), inside.double().argmax(-1), torch.full(inside.shape[:-1], steps))
    return int(first.max())


class SwitchedPolicy(TensorDictModuleBase):
    """The controller a terminal certificate is about: ``pi_w`` outside ``E``, ``K (x - x*)`` inside.

    Args:
        policy (nn.Module): ``pi_w`` (a witness, or any module on observation tensors / a
            :class:`LinearFeedback`), read through ``to_coordinates`` where coordinates differ.
        terminal (TerminalSet): ``E`` and its gain.
        to_coordinates (callable, optional): observations ``[*B, D_obs]`` -> certificate coordinates
            ``[*B, D]``. Default identity (Pointbot).
        observation_key, action_key (NestedKey): Default ``"observation"``, ``"action"``.
    """

    def __init__(
        self,
        policy: nn.Module,
        terminal: TerminalSet,
        *,
        to_coordinates=None,
        observation_key="observation",
        action_key="action",
    ):
        super().__init__()
        self.policy = policy
        self.terminal = terminal
        self.to_coordinates = to_coordinates
        self.in_keys = [observation_key]
        self.out_keys = [action_key]

    def actions(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions ``[*B, D_act]`` at observations ``[*B, D_obs]``."""
        x = obs if self.to_coordinates is None else self.to_coordinates(obs)
        inside = self.terminal.contains(x)
        outer = witness_actions(self.policy, obs)
        inner = ((x.double() - self.terminal.centre.to(x.device)) @ self.terminal.gain.to(x.device).T).to(outer.dtype)
        return torch.where(inside[..., None], inner, outer)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.out_keys[0], self.actions(tensordict.get(self.in_keys[0])))

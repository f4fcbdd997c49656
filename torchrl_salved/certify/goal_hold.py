"""How firmly a witness holds the goal: its equilibrium, and the held push that keeps it out of ``G``.

Under a disturbance held constant, ``w_t = w``, the closed loop ``x+ = f(x, pi_w(x)) + w`` settles
(where it settles) at an equilibrium shifted from the nominal one ``x_eq``; linearised,
``x*(w) = x_eq + (I - J)^-1 w``, ``J`` the closed loop's Jacobian at ``x_eq``. Where the shifted
equilibrium lies outside ``G`` the loop, once it has left ``G``, never comes back: the recurrence
tube's statement (every excursion from ``G`` returns) is false, and so is every level certificate
whose level set's decrease would bring it back. :func:`goal_hold` measures it for a run's witness:

- ``equilibrium``: the state the nominal loop reaches from ``G``'s centre (the goal box's middle)
  after ``settle`` steps, and ``moved``, its last step's length (0 at an equilibrium);
- ``w_hold``: the smallest scale ``c`` at which ``x_eq + c (I - J)^-1 (s * u)`` leaves ``G`` for
  some corner ``s`` of ``[-1, 1]^D`` (``u = w_bar / max w_bar``, the disturbance box's shape; ones
  without disturbance), found by bisection along each corner's ray with ``System.goal`` on points.
  A linear estimate: no proof, a necessary condition for holding ``G`` against pushes above it;
- ``check``, with a disturbance (``w_bar > 0``): the exact loop from ``x_eq`` (from ``G``'s centre
  where ``x_eq`` lies outside ``G``) under the worst corner's push held at ``w_bar``. Where it
  leaves ``G`` and stays outside for ``steps`` steps, that is a real counterexample to the recurrence's return within ``steps`` (``TubeCheck("refuted",
  by="simulation")``, starting at its last state in ``G``, whose disturbance sequence is the held
  push); None where it comes back or never leaves.

Assumptions of ``w_hold``: the loop is differentiable at ``x_eq`` and ``G`` meets each ray from
``x_eq`` in one interval (a ball or a box around ``x_eq``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import nn

from torchrl_salved.certify.closed_loop import witness_actions
from torchrl_salved.certify.systems import System
from torchrl_salved.certify.tube import TubeCheck
from torchrl_salved.validation import check_int

__all__ = ["GoalHold", "goal_hold"]


@dataclass
class GoalHold:
    """What :func:`goal_hold` measured (module docstring).

    Attributes:
        equilibrium (Tensor): ``[D]`` ``x_eq``. moved (float): the settling run's last step's length.
        spectral_radius (float): of ``J`` at ``x_eq`` (< 1: a locally stable equilibrium).
        w_hold (float): the smallest held push, in units of the largest ``w_bar`` component,
            whose linearised equilibrium leaves ``G`` (inf where none does within ``G``'s box).
        corner (Tensor): ``[D]`` the corner ``s`` that attains it.
        check (TubeCheck or None): the exact held push at ``w_bar``: refuted, or None.
    """

    equilibrium: torch.Tensor
    moved: float
    spectral_radius: float
    w_hold: float
    corner: torch.Tensor
    check: TubeCheck | None

    def report(self) -> dict:
        """As JSON (tensors as lists; ``check`` as :meth:`TubeCheck.report`)."""
        return {
            "equilibrium": self.equilibrium.tolist(),
            "equilibrium_norm": float(self.equilibrium.norm()),
            "moved": self.moved,
            "spectral_radius": self.spectral_radius,
            "w_hold": self.w_hold,
            "corner": self.corner.tolist(),
            "check": None if self.check is None else self.check.report(),
        }


def _inside(system: System, x: torch.Tensor) -> torch.Tensor:
    return system.goal(x, x)[0]


def _ray_exit(system: System, x_eq: torch.Tensor, d: torch.Tensor, tol: float = 1e-9) -> float:
    """The smallest ``c >= 0`` with ``x_eq + c d`` outside ``G`` (bisection; inf past ``G``'s box)."""
    if not bool(_inside(system, x_eq[None])[0]):
        return 0.0
    lo, hi = system.goal_box
    width = float((hi - lo).max())
    scale = float(d.abs().max())
    if scale == 0:
        return float("inf")
    top = 2 * width / scale  # x_eq + top d lies outside G's box
    if bool(_inside(system, (x_eq + top * d)[None])[0]):
        return float("inf")
    a, b = 0.0, top
    while b - a > tol * max(1.0, b):
        mid = (a + b) / 2
        a, b = (mid, b) if bool(_inside(system, (x_eq + mid * d)[None])[0]) else (a, mid)
    return b


@torch.no_grad()
def _held_push(system, step, start, w, settle: int, steps: int, origin: str) -> TubeCheck | None:
    """The loop from ``start`` (in ``G``) under ``w`` held: refuted where an excursion from ``G`` has
    ``steps`` states outside it (``x_1 .. x_steps`` after its last state in ``G``, as the falsifier's)."""
    x, last_in, outside = start[None].clone(), start[None].clone(), 0
    for _ in range(settle + steps):
        nxt = step(x, w[None])
        if bool(_inside(system, nxt)[0]):
            last_in, outside = nxt, 0
        else:
            outside += 1
            if outside >= steps:
                return TubeCheck(
                    "refuted",
                    steps,
                    0,
                    reason=f"step {steps}: under a push held at the worst corner, an excursion from G has not "
                    f"returned within {steps} steps (a simulated trajectory from {origin})",
                    state=nxt[0].clone(),
                    disturbance=w.clone(),
                    start=last_in[0].clone(),
                    disturbances=w.expand(steps + 1, -1).clone(),
                    by="simulation",
                )
        x = nxt
    return None


def goal_hold(system: System, policy: nn.Module, *, settle: int = 500, steps: int = 100) -> GoalHold:
    """The goal hold of ``policy`` on ``system`` (module docstring), float64.

    Args:
        system (System): needs ``step_points``, ``observe_points`` and ``goal_box``; its
            ``disturbance`` is the held push's size for ``check``.
        policy (nn.Module): the witness (float64, as the tube takes it).
        settle (int): nominal steps from ``G``'s centre to ``x_eq``, and the most steps the held
            push may take to leave ``G``. Default 500.
        steps (int): the recurrence's return time refuted by ``check``. Default 100.

    Returns:
        GoalHold.
    """
    owner = "goal_hold"
    for name in ("step_points", "observe_points", "goal_box"):
        if getattr(system, name) is None:
            raise ValueError(f"{owner}: system {system.name!r} has no {name}")
    check_int(owner, "settle", settle)
    check_int(owner, "steps", steps)

    def step(x, w):
        return system.step_points(x, witness_actions(policy, system.observe_points(x)), w)

    lo, hi = system.goal_box
    centre = ((lo + hi) / 2).to(torch.float64)
    x = centre[None]
    zero = torch.zeros_like(x)
    moved = 0.0
    with torch.no_grad():
        for _ in range(settle):
            nxt = step(x, zero)
            moved, x = float((nxt - x).norm()), nxt
    x_eq = x[0]
    jac = torch.autograd.functional.jacobian(lambda y: step(y[None], zero)[0], x_eq)
    radius = float(torch.linalg.eigvals(jac).abs().max())
    wbar = system.disturbance.to(torch.float64)
    shape = wbar / wbar.max() if bool((wbar > 0).any()) else torch.ones_like(wbar)
    gain = torch.linalg.inv(torch.eye(system.dim, dtype=torch.float64) - jac)
    corners = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=system.dim)), dtype=torch.float64)
    exits = torch.tensor([_ray_exit(system, x_eq, gain @ (s * shape)) for s in corners])
    worst = corners[int(exits.argmin())]
    check = None
    if bool((wbar > 0).any()):  # from x_eq, or from G's centre where the nominal loop settles outside G
        if not bool(_inside(system, x_eq[None])[0]):
            start, origin = centre, "G's centre"
        elif moved < 1e-9:
            start, origin = x_eq, "the witness's nominal equilibrium"
        else:
            start, origin = x_eq, "its nominal loop's state in G"
        check = _held_push(system, step, start, worst * wbar, settle, steps, origin)
    return GoalHold(x_eq, moved, radius, float(exits.min()), worst, check)

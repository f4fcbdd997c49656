"""Closed loops the exact certificate can speak about: a task's true dynamics as bound functions.

A :class:`System` gives the verifier (:mod:`torchrl_salved.certify.exact`) the box ``B`` in the
certificate's coordinates, the map from those coordinates to the observations that ``V`` and
``pi_w`` read, the one-step dynamics ``x+ = f(x, u) + w``, and box tests for the goal and the
unsafe set (SPEC §11). Built in: Pointbot (:func:`pointbot_system`: coordinates = observations
``[x, y, vx, vy]``, SPEC §1) and Pendulum (:func:`pendulum_system`: coordinates ``(theta,
theta_dot)``, observations ``(cos, sin, theta_dot)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from torchrl_salved.certify.bounds import Bound
from torchrl_salved.certify.region import region_from_states
from torchrl_salved.envs import pendulum as pend
from torchrl_salved.envs.pointbot import DAMPING, GOAL_RADIUS, obstacle_boxes, resolve_layout
from torchrl_salved.envs.teacher import pointbot_linear_model

__all__ = ["System", "has_true_system", "pendulum_system", "pointbot_system", "system_for_task"]

BoxTest = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""``(lo, hi) [N, D] -> (inside, outside)``: every state of the box is in the set / none is."""


@dataclass(frozen=True)
class System:
    """A closed loop's true dynamics in certificate coordinates (all tensors float64).

    Attributes:
        name (str): the task.
        low, high (Tensor): ``[D]`` the box ``B``.
        disturbance (Tensor): ``[D]`` ``w_bar``: every ``|w_i| <= w_bar_i`` is covered.
        observe (callable): ``Bound [N, D] -> Bound [N, D_obs]``, coordinates to observations.
        step (callable): ``(x Bound [N, D], u Bound [N, D_act], w Bound [N, D] or None) -> x+ Bound [N, D]``
            (``w`` None: no disturbance).
        goal (BoxTest): the goal set ``G``. unsafe (BoxTest): the unsafe set.
        to_coordinates (callable): observations ``[M, D_obs]`` -> coordinates ``[M, D]``.
        assumptions (tuple of str): what the dynamics model assumes, for the report.
        observe_points (callable, optional): ``observe`` on plain tensors, ``[*M, D] -> [*M, D_obs]``,
            differentiable (the counterexample search and certified training use it).
        step_points (callable, optional): ``step`` on plain tensors, ``(x [*M, D], u [*M, D_act],
            w [*M, D]) -> x+ [*M, D]``, differentiable in ``x``, ``u`` and ``w``.
        goal_box (tuple of Tensor, optional): ``(low, high)`` ``[D]``, a box that holds ``G`` (the
            recurrence tube starts from its states in ``G``).
        unsafe_distance (callable, optional): ``x [*M, D] -> [*M]`` the signed distance from ``x``
            to the unsafe set in coordinate units (negative inside), differentiable almost
            everywhere (the witness refit's clearance term uses it; no proof does).
        linear (tuple of Tensor, optional): ``(A [D, D], B [D, D_act], u_low [D_act], u_high [D_act])``
            where the dynamics are exactly ``x+ = A x + B clip(u, u_low, u_high) + w`` (the terminal
            set's closed form, :mod:`~torchrl_salved.certify.terminal`, uses it); None otherwise.
    """

    name: str
    low: torch.Tensor
    high: torch.Tensor
    disturbance: torch.Tensor
    observe: Callable[[Bound], Bound]
    step: Callable[[Bound, Bound, Bound], Bound]
    goal: BoxTest
    unsafe: BoxTest
    to_coordinates: Callable[[torch.Tensor], torch.Tensor]
    assumptions: tuple[str, ...] = ()
    observe_points: Callable[[torch.Tensor], torch.Tensor] | None = None
    step_points: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None = None
    unsafe_distance: Callable[[torch.Tensor], torch.Tensor] | None = None
    goal_box: tuple[torch.Tensor, torch.Tensor] | None = None
    linear: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    @property
    def dim(self) -> int:
        return self.low.numel()


def _ball_test(radius: float) -> BoxTest:
    """``||x|| <= radius`` (closed, centred at the origin)."""

    def test(lo, hi):
        far = torch.maximum(lo.pow(2), hi.pow(2)).sum(-1)
        near = torch.clamp(torch.maximum(lo, -hi), min=0).pow(2).sum(-1)
        return far <= radius**2, near > radius**2

    return test


def _obstacle_test(boxes: torch.Tensor) -> BoxTest:
    """Inside one of the ``[M, 2, 2]`` obstacles (bounds inclusive, on ``(x, y)``)."""

    def test(lo, hi):
        if boxes.numel() == 0:
            false = torch.zeros(lo.shape[0], dtype=torch.bool, device=lo.device)
            return false, ~false
        omin, omax = boxes[:, :, 0].to(lo), boxes[:, :, 1].to(lo)  # [M, 2]
        plo, phi = lo[:, None, :2], hi[:, None, :2]  # [N, 1, 2]
        meets = ((phi >= omin) & (plo <= omax)).all(-1)  # [N, M]
        holds = ((plo >= omin) & (phi <= omax)).all(-1)
        return holds.any(-1), ~meets.any(-1)

    return test


def _obstacle_distance(boxes: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    """The signed distance of ``x [*M, D]``'s ``(x, y)`` to the nearest of the ``[K, 2, 2]`` obstacles
    (Euclidean outside, minus the depth inside); ``+inf`` without obstacles."""

    def distance(x: torch.Tensor) -> torch.Tensor:
        if boxes.numel() == 0:
            return torch.full(x.shape[:-1], math.inf, dtype=x.dtype, device=x.device)
        omin, omax = boxes[:, :, 0].to(x), boxes[:, :, 1].to(x)  # [K, 2]
        p = x[..., None, :2]  # [*M, 1, 2]
        outside = torch.clamp(torch.maximum(omin - p, p - omax), min=0).norm(dim=-1)  # [*M, K]
        depth = torch.minimum(p - omin, omax - p).min(-1).values.clamp(min=0)
        return torch.where(outside > 0, outside, -depth).min(-1).values

    return distance


def pointbot_system(layout, low, high, *, disturbance: float = 0.15) -> System:
    """Pointbot ``layout``'s closed loop on the box ``[low, high]`` (SPEC §1, §11).

    ``x+ = (x + vx, y + vy, 0.8 vx + clip(u_x), 0.8 vy + clip(u_y)) + w``. The freeze rule
    inside an obstacle is not modelled: the certificate proves that the set holds no obstacle
    state, so it never applies there.

    Args:
        layout (int or str): ``1..4`` or ``"pointbot2"``.
        low, high (Tensor): ``[4]`` the box ``B``.
        disturbance (float or Tensor): ``w_bar`` per component. Default 0.15 (3 noise std).

    Examples:
        >>> s = pointbot_system(2, -torch.ones(4) * 60, torch.ones(4) * 60)
        >>> s.goal(torch.zeros(1, 4), torch.full((1, 4), 0.4))
        (tensor([True]), tensor([False]))
    """
    layout = resolve_layout(layout)

    def step(x: Bound, u: Bound, w: Bound) -> Bound:
        pos, vel = x[:, :2], x[:, 2:]
        nxt = Bound.cat([pos + vel, vel * DAMPING + u.clamp(-1.0, 1.0)])
        return nxt if w is None else nxt + w

    def step_points(x: torch.Tensor, u: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        pos, vel = x[..., :2], x[..., 2:]
        return torch.cat([pos + vel, vel * DAMPING + u.clamp(-1.0, 1.0)], -1) + w

    return System(
        name=f"pointbot{layout}",
        low=torch.as_tensor(low, dtype=torch.float64).reshape(4),
        high=torch.as_tensor(high, dtype=torch.float64).reshape(4),
        disturbance=torch.as_tensor(disturbance, dtype=torch.float64).expand(4).clone(),
        observe=lambda x: x,
        step=step,
        goal=_ball_test(GOAL_RADIUS),
        unsafe=_obstacle_test(obstacle_boxes(layout).double()),
        to_coordinates=lambda obs: obs.double(),
        assumptions=("true Pointbot dynamics (SPEC §1), additive disturbance |w_i| <= w_bar_i",),
        observe_points=lambda x: x,
        step_points=step_points,
        unsafe_distance=_obstacle_distance(obstacle_boxes(layout).double()),
        goal_box=(
            torch.full((4,), -GOAL_RADIUS, dtype=torch.float64),
            torch.full((4,), GOAL_RADIUS, dtype=torch.float64),
        ),
        linear=(
            *pointbot_linear_model(torch.float64),
            -torch.ones(2, dtype=torch.float64),
            torch.ones(2, dtype=torch.float64),
        ),
    )


def pendulum_system(low, high, *, disturbance: float = 0.0) -> System:
    """Pendulum's closed loop in ``(theta, theta_dot)`` on the box ``[low, high]``.

    gymnasium's step (:func:`torchrl_salved.envs.pendulum.dynamics`): ``theta_dot' =
    clip(theta_dot + (15 sin theta + 3 clip(u, -2, 2)) 0.05, -8, 8)``, ``theta' = theta + 0.05
    theta_dot'``; the observation is ``(cos theta, sin theta, theta_dot)``. ``theta'`` is not
    wrapped: ``x+`` must stay in the box, a stronger demand than the wrapped angle.

    Args:
        low, high (Tensor): ``[2]``, inside ``[-pi, pi] x [-8, 8]``.
        disturbance (float or Tensor): ``w_bar`` on ``(theta, theta_dot)``. Default 0 (the env
            is deterministic).
    """
    dt = pend.DT
    gain = 3 * pend.G / (2 * pend.LENGTH)
    torque = 3.0 / (pend.MASS * pend.LENGTH**2)

    def observe(x: Bound) -> Bound:
        th = x[:, 0]
        return Bound.cat([th.cos().unsqueeze(1), th.sin().unsqueeze(1), x[:, 1:2]])

    def step(x: Bound, u: Bound, w: Bound) -> Bound:
        th, thdot = x[:, 0], x[:, 1]
        tau = u[:, 0].clamp(-pend.MAX_TORQUE, pend.MAX_TORQUE)
        new_thdot = (thdot + (th.sin() * gain + tau * torque) * dt).clamp(-pend.MAX_SPEED, pend.MAX_SPEED)
        new_th = th + new_thdot * dt
        nxt = Bound.cat([new_th.unsqueeze(1), new_thdot.unsqueeze(1)])
        return nxt if w is None else nxt + w

    def observe_points(x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[..., 0].cos(), x[..., 0].sin(), x[..., 1]], -1)

    def step_points(x: torch.Tensor, u: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        th, thdot = x[..., 0], x[..., 1]
        tau = u[..., 0].clamp(-pend.MAX_TORQUE, pend.MAX_TORQUE)
        new_thdot = (thdot + (th.sin() * gain + tau * torque) * dt).clamp(-pend.MAX_SPEED, pend.MAX_SPEED)
        return torch.stack([th + new_thdot * dt, new_thdot], -1) + w

    def goal(lo, hi):
        inside = (lo[:, 0] > -pend.GOAL_ANGLE) & (hi[:, 0] < pend.GOAL_ANGLE)
        inside &= (lo[:, 1] > -pend.GOAL_SPEED) & (hi[:, 1] < pend.GOAL_SPEED)
        outside = (hi[:, 0] <= -pend.GOAL_ANGLE) | (lo[:, 0] >= pend.GOAL_ANGLE)
        outside |= (hi[:, 1] <= -pend.GOAL_SPEED) | (lo[:, 1] >= pend.GOAL_SPEED)
        return inside, outside

    def unsafe(lo, hi):
        limit = pend.SPEED_LIMIT
        return (lo[:, 1] > limit) | (hi[:, 1] < -limit), (lo[:, 1] >= -limit) & (hi[:, 1] <= limit)

    low = torch.as_tensor(low, dtype=torch.float64).reshape(2)
    high = torch.as_tensor(high, dtype=torch.float64).reshape(2)
    if low[0] < -math.pi - 1e-6 or high[0] > math.pi + 1e-6:
        raise ValueError(
            f"pendulum_system: the theta range must lie in [-pi, pi], got [{float(low[0])}, {float(high[0])}]"
        )
    low[0], high[0] = max(float(low[0]), -math.pi), min(float(high[0]), math.pi)  # float32 pi is past pi
    return System(
        name="pendulum",
        low=low,
        high=high,
        disturbance=torch.as_tensor(disturbance, dtype=torch.float64).expand(2).clone(),
        observe=observe,
        step=step,
        goal=goal,
        unsafe=unsafe,
        to_coordinates=lambda obs: torch.stack([pend.angle(obs.double()), obs[..., 2].double()], -1),
        assumptions=("gymnasium Pendulum-v1 dynamics (g = 10, dt = 0.05), theta not wrapped inside the box",),
        observe_points=observe_points,
        step_points=step_points,
        unsafe_distance=lambda x: pend.SPEED_LIMIT - x[..., 1].abs(),
        goal_box=(
            torch.tensor([-pend.GOAL_ANGLE, -pend.GOAL_SPEED], dtype=torch.float64),
            torch.tensor([pend.GOAL_ANGLE, pend.GOAL_SPEED], dtype=torch.float64),
        ),
    )


def has_true_system(task: str) -> bool:
    """Whether :func:`system_for_task` has the true dynamics of the task named ``task`` built in.

    Examples:
        >>> has_true_system("pointbot2"), has_true_system("pendulum"), has_true_system("mypackage:cart")
        (True, True, False)
    """
    return isinstance(task, str) and (task.startswith("pointbot") or task == "pendulum")


def system_for_task(
    task: str, states: torch.Tensor, *, pad: float = 0.1, min_pad: float = 1.0, disturbance=None
) -> System:
    """The built-in :class:`System` of ``task`` on the padded box of ``states`` (observations ``[M, D_obs]``).

    Args:
        task (str): ``pointbot1..4`` or ``pendulum``.
        states (Tensor): e.g. every demo state; the box is their padded bounding box in
            certificate coordinates (:func:`~torchrl_salved.certify.region_from_states`).
        pad, min_pad (float): the padding (fraction of the extent, smallest per side).
        disturbance (float, optional): ``w_bar``. Default 3 noise std (Pointbot 0.15,
            Pendulum 0: deterministic).

    Raises:
        ValueError: for a task without a stateless copy of its dynamics here.
    """
    if task.startswith("pointbot"):
        box = region_from_states(states.float(), pad=pad, min_pad=min_pad).double()
        return pointbot_system(task, box[0], box[1], disturbance=0.15 if disturbance is None else disturbance)
    if task == "pendulum":
        coords = torch.stack([pend.angle(states.double()), states[..., 2].double()], -1)
        box = region_from_states(coords.float(), pad=pad, min_pad=min_pad).double()
        box[0, 0], box[1, 0] = max(float(box[0, 0]), -math.pi), min(float(box[1, 0]), math.pi)
        box[0, 1], box[1, 1] = max(float(box[0, 1]), -pend.MAX_SPEED), min(float(box[1, 1]), pend.MAX_SPEED)
        return pendulum_system(box[0], box[1], disturbance=0.0 if disturbance is None else disturbance)
    raise ValueError(  # has_true_system(task) is False
        f"system_for_task: the exact certificate needs the true dynamics as bound functions; built in for pointbot1..4 "
        f"and pendulum, not {task!r} (use the model certificate)"
    )

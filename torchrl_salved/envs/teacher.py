"""The scripted LQR teacher of SAVED/SALVED and the collection of its demonstrations.

Reference: Thananjeyan et al., SAVED, arXiv:1905.13402 (Pointbot demonstrations); SPEC §2.

The teacher plays open-loop phases, then a finite-horizon time-varying LQR controller for the
noise-free linear Pointbot dynamics, with exploration noise early in the episode. Its demos are
deliberately sub-optimal (they pass high over the obstacles), which is what SAVED and SALVED
must improve on.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_salved.envs.pointbot import DAMPING, PointBotEnv, in_goal, resolve_layout
from torchrl_salved.validation import check_int

__all__ = ["LQRTeacher", "collect_demonstrations", "lqr_gains", "pointbot_linear_model"]


def pointbot_linear_model(dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A [4, 4], B [4, 2])`` of the noise-free Pointbot dynamics ``s' = A s + B a``."""
    A = torch.tensor([[1, 0, 1, 0], [0, 1, 0, 1], [0, 0, DAMPING, 0], [0, 0, 0, DAMPING]], dtype=dtype)
    B = torch.tensor([[0, 0], [0, 0], [1, 0], [0, 1]], dtype=dtype)
    return A, B


def lqr_gains(A: torch.Tensor, B: torch.Tensor, Q: torch.Tensor, R: torch.Tensor, horizon: int) -> torch.Tensor:
    """Time-varying finite-horizon LQR gains by the backward Riccati recursion.

    Minimises ``sum_{t<T} (s_t^T Q s_t + a_t^T R a_t) + s_T^T Q s_T`` with ``a_t = K_t s_t``:
    ``P_T = Q``, ``K_t = -(R + B^T P_{t+1} B)^{-1} B^T P_{t+1} A``,
    ``P_t = Q + A^T P_{t+1} (A + B K_t)``. The gain at step ``t`` uses ``P_{t+1}`` (the
    reference code uses a stale matrix there; SPEC §2).

    Args:
        A (Tensor): ``[D_obs, D_obs]``. B (Tensor): ``[D_obs, D_act]``.
        Q (Tensor): ``[D_obs, D_obs]``. R (Tensor): ``[D_act, D_act]``.
        horizon (int): ``T``, the number of gains.

    Returns:
        Tensor ``[T, D_act, D_obs]``: ``K_t`` for ``t = 0..T-1``.

    Examples:
        >>> A, B = pointbot_linear_model()
        >>> K = lqr_gains(A, B, torch.eye(4, dtype=A.dtype), 50 * torch.eye(2, dtype=A.dtype), 100)
        >>> K.shape
        torch.Size([100, 2, 4])
    """
    P = Q.clone()
    gains = []
    for _ in range(horizon):
        K = -torch.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A + B @ K)
        P = 0.5 * (P + P.T)
        gains.append(K)
    return torch.stack(gains[::-1])


class LQRTeacher(TensorDictModuleBase):
    """The sub-optimal scripted demonstrator of SPEC §2, as a TorchRL policy.

    Reads ``"observation"`` ``[*B, 4]`` and ``"step_count"`` ``[*B, 1]``; writes
    ``"action"`` ``[*B, 2]`` (clipped to ``[-1, 1]``, so it is the action actually applied).

    Phases (``t`` is the step count):
        - layout 1: ``(0.1, 0.1)`` for ``t < 50``, then LQR;
        - layouts 2-4: ``(0.1, 0.25)`` for ``t < 25``, ``(0.4, 0)`` for ``25 <= t < 50``,
          ``(0, -0.5)`` for ``50 <= t <= 66``, then LQR.
    Exploration noise ``N(0, action_noise^2)`` is added to each component at step ``t`` when
    ``t < n_t``, with ``n_t`` uniform on ``{0..65}`` (layout 1) or ``{0..99}`` (2-4), drawn
    afresh at every step and for every batch element.

    Args:
        layout (int or str): Pointbot layout ``1..4`` or its name.
        q_weight (float): ``Q = q_weight I4``. Default 1 (SPEC §2).
        r_weight (float): ``R = r_weight I2``. Default 50 (SPEC §2).
        horizon (int): LQR horizon, also the episode length. Default 100.
        action_noise (float): exploration noise std. Default 0.2 (SPEC §2).
        generator (torch.Generator, optional): source of the exploration noise.

    Examples:
        >>> env = PointBotEnv(1, seed=0)
        >>> teacher = LQRTeacher(1, generator=torch.Generator().manual_seed(0))
        >>> env.rollout(100, teacher)["action"].shape
        torch.Size([100, 2])
    """

    in_keys = ["observation", "step_count"]
    out_keys = ["action"]

    def __init__(
        self,
        layout: int | str,
        *,
        q_weight: float = 1.0,
        r_weight: float = 50.0,
        horizon: int = 100,
        action_noise: float = 0.2,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        self.layout = resolve_layout(layout)
        A, B = pointbot_linear_model()
        gains = lqr_gains(A, B, q_weight * torch.eye(4, dtype=A.dtype), r_weight * torch.eye(2, dtype=A.dtype), horizon)
        self.register_buffer("gains", gains.float())  # [T, 2, 4]
        self.action_noise = float(action_noise)
        self.noise_horizon = 66 if self.layout == 1 else 100
        self.generator = generator if generator is not None else torch.Generator()

    def open_loop(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``t [*B] -> (action [*B, 2], use_lqr bool [*B])`` of the scripted phases."""
        a = torch.zeros((*t.shape, 2), device=t.device)
        if self.layout == 1:
            a[t < 50] = torch.tensor([0.1, 0.1], device=t.device)
            return a, t >= 50
        a[t < 25] = torch.tensor([0.1, 0.25], device=t.device)
        a[(t >= 25) & (t < 50)] = torch.tensor([0.4, 0.0], device=t.device)
        a[(t >= 50) & (t <= 66)] = torch.tensor([0.0, -0.5], device=t.device)
        return a, t > 66

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        t = tensordict.get("step_count")[..., 0]
        scripted, use_lqr = self.open_loop(t)
        K = self.gains.to(obs.device)[t.clamp(max=self.gains.shape[0] - 1)]  # [*B, 2, 4]
        lqr = (K @ obs[..., None])[..., 0]
        action = torch.where(use_lqr[..., None], lqr, scripted)
        gen = self.generator
        n_t = torch.randint(0, self.noise_horizon, t.shape, generator=gen, device=gen.device).to(t.device)
        eps = torch.randn(action.shape, generator=gen, device=gen.device).to(action.device)
        action = action + (t < n_t)[..., None] * self.action_noise * eps
        return tensordict.set("action", action.clamp(-1.0, 1.0))


def demo_accepted(rollout: TensorDictBase, in_goal) -> torch.Tensor:
    """``[N]`` bool: which of the ``N`` rollouts ``[N, T]`` end in the goal (``in_goal`` of the last
    next observation) and never violate the constraint (``violation`` at no step, before or after)."""
    return (
        in_goal(rollout["next", "observation"][:, -1])
        & ~rollout["next", "violation"].any(-2).squeeze(-1)
        & ~rollout["violation"].any(-2).squeeze(-1)
    )


def accepted_rollouts(env, policy, steps: int, num_demos: int, in_goal, max_attempts: int, owner: str):
    """Roll ``policy`` out in ``env`` (batch ``[B]``, ``steps`` steps) round after round until
    ``num_demos`` rollouts pass :func:`demo_accepted`.

    Returns:
        tuple: the first ``num_demos`` accepted rollouts ``[num_demos, steps]``, the number of
        rollouts drawn, and the number drawn up to and including the ``num_demos``-th accepted one.

    Raises:
        RuntimeError: naming ``owner``, if fewer than ``num_demos`` are accepted in ``max_attempts`` rounds.
    """
    batch = env.batch_size[0]
    accepted, drawn = [], 0
    for _ in range(max_attempts):
        rollout = env.rollout(steps, policy, auto_reset=True)
        drawn += batch
        ok = demo_accepted(rollout, in_goal)
        accepted.append(rollout[ok])
        if sum(a.shape[0] for a in accepted) >= num_demos:
            break
    else:
        got = sum(a.shape[0] for a in accepted)
        raise RuntimeError(f"{owner}: only {got} of {num_demos} demos accepted after {drawn} rollouts")
    n_before = sum(a.shape[0] for a in accepted[:-1])
    last_ok = ok.nonzero().squeeze(-1)
    until_last = drawn - batch + int(last_ok[num_demos - n_before - 1]) + 1
    return torch.cat(accepted, 0)[:num_demos], drawn, until_last


def collect_demonstrations(
    layout: int | str,
    num_demos: int = 100,
    seed: int = 0,
    device=None,
    *,
    batch: int | None = None,
    max_attempts: int = 100,
    env_kwargs: dict | None = None,
) -> TensorDictBase:
    """Roll out the LQR teacher until ``num_demos`` collision-free demos end in the goal.

    Rollouts are drawn in parallel batches; one whose final state is outside the goal set, or
    that visits an obstacle, is discarded (SPEC §2). The first ``num_demos`` accepted ones, in
    draw order, are returned, so the result depends on ``seed`` only.

    Args:
        layout (int or str): Pointbot layout ``1..4`` or its name.
        num_demos (int): demonstrations to return. Default 100 (SPEC §2).
        seed (int): seeds the env and the teacher noise.
        device: torch device.
        batch (int, optional): rollouts drawn per round. Default ``num_demos``.
        max_attempts (int): give up after this many rounds.
        env_kwargs (dict, optional): extra :class:`PointBotEnv` arguments (e.g. ``noise_scale``).

    Returns:
        TensorDict ``[num_demos, T]`` (``T = max_steps = 100``) in TorchRL's rollout format:
        ``observation``, ``action``, ``step_count``, ``violation``, done flags and ``next``
        with the same plus ``reward``; ``attempts`` (the number of rollouts drawn) is stored
        in ``result.get_non_tensor("attempts")``.

    Raises:
        ValueError: for a bad layout or ``num_demos < 1``.
        RuntimeError: if fewer than ``num_demos`` are accepted within ``max_attempts`` rounds.

    Examples:
        >>> demos = collect_demonstrations(1, num_demos=4, seed=0)
        >>> demos.shape
        torch.Size([4, 100])
        >>> bool(demos["next", "violation"].any())
        False
    """
    layout = resolve_layout(layout)
    check_int("collect_demonstrations", "num_demos", num_demos)
    batch = num_demos if batch is None else batch
    env = PointBotEnv(layout, batch_size=(batch,), device=device, seed=seed, **(env_kwargs or {}))
    teacher = LQRTeacher(layout, horizon=env.max_steps, generator=torch.Generator().manual_seed(seed + 1))
    demos, _, attempts = accepted_rollouts(
        env, teacher, env.max_steps, num_demos, in_goal, max_attempts, "collect_demonstrations"
    )
    demos.set_non_tensor("attempts", attempts)
    return demos

"""The four Pointbot tasks as native gymnasium envs, and their gymnasium ids.

:class:`PointBotGymEnv` is a plain ``gymnasium.Env`` (numpy in, numpy out) built on the task's
tensor functions of :mod:`~torchrl_salved.envs.pointbot`; for the same seed and actions it gives
the numbers of ``PointBotEnv(layout, seed=seed)``. Nothing is registered on import:
:func:`register_gym_envs` registers ``SalvedPointBot1-v0`` ... ``SalvedPointBot4-v0``, and
``gymnasium.make("torchrl_salved.envs.gym_register:SalvedPointBot2-v0")`` imports a module that
calls it (gymnasium 1.x has no plugin entry points).
"""

from __future__ import annotations

import importlib.util

import gymnasium
import numpy as np
import torch

from torchrl_salved.envs.pointbot import (
    ACTION_DIM,
    DAMPING,
    LAYOUTS,
    START_STATES,
    STATE_DIM,
    dynamics,
    in_obstacle,
    obstacle_boxes,
    resolve_layout,
    step_cost,
)
from torchrl_salved.validation import check_finite, check_int

__all__ = ["GYM_IDS", "PointBotGymEnv", "register_gym_envs"]

GYM_IDS: dict[int, str] = {k: f"SalvedPointBot{k}-v0" for k in LAYOUTS}
"""Gymnasium id of each layout."""

_NOISE_SIGMAS = 10.0
"""The observation box holds every state reached with noise draws within this many standard
deviations (a larger draw has probability below 1e-22)."""


def _state_bound(layout: int, noise_scale: float, start_noise: float, max_steps: int) -> np.ndarray:
    """``[4]`` half-widths of a box around the origin that holds every state of an episode.

    With each noise draw within ``_NOISE_SIGMAS`` standard deviations, ``|v_t| <= |v_0| +
    (1 + n) / (1 - DAMPING)`` (unit force, damping, noise ``n``) and ``|p_t| <= |p_0| + t v_max``.
    """
    start = np.abs(np.asarray(START_STATES[layout], dtype=np.float64)) + _NOISE_SIGMAS * start_noise
    v_max = start[2:].max() + (1.0 + _NOISE_SIGMAS * noise_scale) / (1.0 - DAMPING)
    p_max = start[:2].max() + max_steps * (v_max + _NOISE_SIGMAS * noise_scale)
    return np.array([p_max, p_max, v_max, v_max], dtype=np.float32)


class PointBotGymEnv(gymnasium.Env):
    """A Pointbot task (SPEC §1) as a gymnasium env: drive a damped point mass to the origin.

    - observation: float32 ``[4]`` state ``[x, y, vx, vy]`` in a ``Box`` wide enough for any
      episode of ``max_steps`` steps (see :func:`_state_bound`);
    - action: float32 ``[2]`` force in ``[-1, 1]^2`` (also clipped inside the step);
    - reward: ``-c(s)`` of the state before the step, ``c(s) = 1[||s|| > 1] + 1[s in an
      obstacle]``;
    - ``terminated`` is always False; ``truncated`` is True once ``max_steps`` steps are taken
      (a time limit);
    - ``info["violation"]`` (bool): the state after the step is inside an obstacle, and
      ``info["cost"]`` (float32, 0 or 1) the same as Safety-Gymnasium's constraint cost;
      ``reset`` returns them for the start state.

    The noise comes from a torch generator seeded by ``reset(seed=...)``.

    Args:
        layout (int or str): ``1..4`` or ``"pointbot1"`` ... ``"pointbot4"``. Default 1.
        noise_scale (float): std of the process noise on each state component. Default 0.05.
        start_noise (float): std of the noise added to the start state. Default 1.0.
        max_steps (int): episode length. Default 100.
        render_mode (str, optional): ``"rgb_array"`` (offered when matplotlib is installed,
            the ``plot`` extra) or None. Default None.

    Examples:
        >>> env = PointBotGymEnv("pointbot2")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype, bool(info["violation"]), float(info["cost"])
        ((4,), dtype('float32'), False, 0.0)
        >>> obs, reward, terminated, truncated, info = env.step(np.ones(2, dtype=np.float32))
        >>> reward, terminated, truncated
        (-1.0, False, False)
    """

    metadata = {
        "render_modes": ["rgb_array"] if importlib.util.find_spec("matplotlib") else [],
        "render_fps": 10,
    }

    def __init__(
        self,
        layout: int | str = 1,
        *,
        noise_scale: float = 0.05,
        start_noise: float = 1.0,
        max_steps: int = 100,
        render_mode: str | None = None,
    ):
        self.layout = resolve_layout(layout)
        for name, value in (("noise_scale", noise_scale), ("start_noise", start_noise)):
            check_finite("PointBotGymEnv", name, value, minimum=0)
        check_int("PointBotGymEnv", "max_steps", max_steps)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"PointBotGymEnv: render_mode must be None or one of "
                f"{self.metadata['render_modes']} (rgb_array needs matplotlib: pip install "
                f"'torchrl_salved[plot]'), got {render_mode!r}"
            )
        self.noise_scale = float(noise_scale)
        self.start_noise = float(start_noise)
        self.max_steps = max_steps
        self.render_mode = render_mode
        high = _state_bound(self.layout, self.noise_scale, self.start_noise, max_steps)
        self.observation_space = gymnasium.spaces.Box(-high, high, (STATE_DIM,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._boxes = obstacle_boxes(self.layout)
        self._start = torch.tensor(START_STATES[self.layout], dtype=torch.float32)
        self._rng = torch.Generator()
        self._rng_seeded = False
        self._state = self._start.clone()
        self._steps = 0
        self._path = [self._state[:2].numpy().copy()]  # positions of this episode, for render()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode at ``START_STATES[layout] + N(0, start_noise^2 I)``.

        ``seed`` seeds the noise of this and the following episodes (as ``PointBotEnv(seed=)``);
        ``options`` is unused.
        """
        super().reset(seed=seed)
        if seed is not None:
            self._rng.manual_seed(int(seed))
        elif not self._rng_seeded:
            self._rng.manual_seed(int(self.np_random.integers(2**62)))
        self._rng_seeded = True
        noise = torch.randn(STATE_DIM, generator=self._rng, dtype=torch.float32)
        self._state = self._start + self.start_noise * noise
        self._steps = 0
        self._path = [self._state[:2].numpy().copy()]
        return self._state.numpy().copy(), self._info()

    def step(self, action):
        """One step; ``action`` is any array-like of 2 finite numbers."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"PointBotGymEnv.step: action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"PointBotGymEnv.step: action must be finite, got {action.tolist()}")
        noise = None
        if self.noise_scale > 0:
            noise = self.noise_scale * torch.randn(STATE_DIM, generator=self._rng, dtype=torch.float32)
        state = self._state
        reward = -float(step_cost(state, self._boxes))
        self._state = dynamics(state, torch.from_numpy(action), noise, self._boxes)
        self._steps += 1
        self._path.append(self._state[:2].numpy().copy())
        truncated = self._steps >= self.max_steps
        return self._state.numpy().copy(), reward, False, truncated, self._info()

    def _info(self) -> dict:
        """``violation`` (``np.bool_``) and ``cost`` (``np.float32``) of the current
        state; numpy scalars so that TorchRL's ``default_info_dict_reader`` reads them."""
        violation = np.bool_(in_obstacle(self._state, self._boxes).item())
        return {"violation": violation, "cost": np.float32(violation)}

    def render(self):
        """``"rgb_array"``: the task map with this episode's path, uint8 ``[H, W, 3]``; else None."""
        if self.render_mode != "rgb_array":
            return None
        from torchrl_salved.envs.render import draw_task, require_matplotlib

        plt = require_matplotlib()
        fig, ax = plt.subplots(figsize=(4, 4), dpi=80)
        try:
            draw_task(ax, self.layout)
            path = np.stack(self._path)
            ax.plot(path[:, 0], path[:, 1], color="tab:blue", linewidth=1.0, zorder=5)
            ax.plot(path[-1:, 0], path[-1:, 1], marker="o", color="tab:red", markersize=4, zorder=6)
            fig.canvas.draw()
            return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        finally:
            plt.close(fig)


def register_gym_envs() -> list[str]:
    """Register the four tasks with gymnasium as ``SalvedPointBot1-v0`` ... ``SalvedPointBot4-v0``.

    Each id makes a :class:`PointBotGymEnv` of its layout (keyword arguments of
    ``gymnasium.make`` go to the env). Registering again is a no-op.

    Returns:
        list of the ids.

    Examples:
        >>> import gymnasium
        >>> register_gym_envs()
        ['SalvedPointBot1-v0', 'SalvedPointBot2-v0', 'SalvedPointBot3-v0', 'SalvedPointBot4-v0']
        >>> obs, info = gymnasium.make("SalvedPointBot2-v0").reset(seed=0)
        >>> obs.shape
        (4,)
    """
    for layout, gym_id in GYM_IDS.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(gym_id, entry_point=f"{__name__}:PointBotGymEnv", kwargs={"layout": layout})
    return list(GYM_IDS.values())

"""What the stateless task envs (:class:`~torchrl_salved.envs.PointBotEnv`,
:class:`~torchrl_salved.envs.PendulumDynamicsEnv`) share: their specs around the task's own
observation and action specs, the tensordict a reset returns, and the seeding of an env's generator.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase

__all__ = ["reset_state", "seeded_generator", "set_task_specs"]


def set_task_specs(env: EnvBase, observation: TensorSpec, action: TensorSpec) -> None:
    """Set the specs of a stateless task env of batch ``[*B] = env.batch_size``.

    - observation spec: ``observation`` (given), ``step_count`` (int64 ``[*B, 1]`` in
      ``[0, env.max_steps]``) and ``violation`` (bool ``[*B, 1]``, the constraint);
    - state spec: ``observation`` and ``step_count`` again, since a stateless env reads what it
      observes (TorchRL's pendulum pattern), so wrappers that carry only the state keys (e.g.
      gymnasium's) still work;
    - action spec ``action`` (given), reward float ``[*B, 1]``, done flags ``done``,
      ``terminated``, ``truncated`` (bool ``[*B, 1]``).
    """
    batch, device = env.batch_size, env.device

    def flag():
        return Categorical(n=2, shape=(*batch, 1), dtype=torch.bool, device=device)

    env.observation_spec = Composite(
        observation=observation,
        step_count=Bounded(low=0, high=env.max_steps, shape=(*batch, 1), dtype=torch.int64, device=device),
        violation=flag(),
        shape=batch,
        device=device,
    )
    env.state_spec = Composite(
        observation=env.observation_spec["observation"].clone(),
        step_count=env.observation_spec["step_count"].clone(),
        shape=batch,
        device=device,
    )
    env.action_spec = action
    env.reward_spec = Unbounded(shape=(*batch, 1), dtype=torch.float32, device=device)
    env.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=batch, device=device)


def reset_state(env: EnvBase, observation: torch.Tensor, violation: torch.Tensor) -> TensorDict:
    """The reset tensordict ``[*B]`` of a stateless task env (the keys of :func:`set_task_specs`).

    Args:
        env (EnvBase): the env (its device).
        observation (Tensor): ``[*B, D_obs]`` start states.
        violation (Tensor): ``[*B]`` bool, the constraint at the start states.

    Returns:
        TensorDict: ``observation``, ``step_count`` 0, ``violation`` ``[*B, 1]`` and the done
        flags, all false, ``[*B, 1]``.
    """
    batch = observation.shape[:-1]
    false = torch.zeros((*batch, 1), dtype=torch.bool, device=env.device)
    return TensorDict(
        {
            "observation": observation,
            "step_count": torch.zeros((*batch, 1), dtype=torch.int64, device=env.device),
            "violation": violation[..., None],
            "done": false,
            "terminated": false.clone(),
            "truncated": false.clone(),
        },
        batch_size=batch,
        device=env.device,
    )


def seeded_generator(seed: int | None, device) -> torch.Generator:
    """A generator on ``device`` seeded with ``seed``; ``None`` draws the seed from torch's global generator.

    Examples:
        >>> seeded_generator(3, "cpu").initial_seed()
        3
    """
    rng = torch.Generator(device=device)
    if seed is None:
        seed = int(torch.empty((), dtype=torch.int64).random_().item())
    rng.manual_seed(int(seed))
    return rng

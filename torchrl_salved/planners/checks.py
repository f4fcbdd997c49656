"""Checks of :class:`~torchrl_salved.planners.SafeCEMPlanner`'s inputs that are not plain numbers:
the objects given to its constructor, the proven level, the ``env_ids`` of a reset, and the
observation of a call whose candidates are all non-finite. Each raises an error that names the argument; nothing
here plans.
"""

from __future__ import annotations

import math
from numbers import Real

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase

__all__ = ["check_objects", "check_proven_level", "check_witness", "nonfinite_error", "reset_rows"]


def check_objects(env, value, safe_set, generator, diagnostics_key) -> None:
    """Refuse a ``value``, ``safe_set``, ``generator`` or ``diagnostics_key`` the planner cannot use.

    Raises:
        TypeError: a value that is not callable, a safe set that is neither a TensorDict module
            nor has ``contains``, a generator that is not a ``torch.Generator``, a
            ``diagnostics_key`` that is not a ``str``.
        ValueError: a generator on another device type than the env.
    """
    if value is not None and not callable(value):
        raise TypeError(f"SafeCEMPlanner: value must be a TensorDictModule or callable, got {value!r}")
    if safe_set is not None and not (
        isinstance(safe_set, TensorDictModuleBase) or callable(getattr(safe_set, "contains", None))
    ):
        raise TypeError(
            "SafeCEMPlanner: safe_set must be a TensorDictModule writing safe_key or an object "
            f"with contains(states) -> bool, got {safe_set!r}"
        )
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"SafeCEMPlanner: generator must be a torch.Generator, got {generator!r}")
    if (
        generator is not None
        and env.device is not None
        and (torch.device(generator.device).type != torch.device(env.device).type)
    ):
        raise ValueError(
            f"SafeCEMPlanner: generator must be on the env's device {env.device}, got one on "
            f"{generator.device}; make it with torch.Generator(device=env.device)"
        )
    if not isinstance(diagnostics_key, str):
        raise TypeError(f"SafeCEMPlanner: diagnostics_key must be a str, got {diagnostics_key!r}")


def check_witness(witness, observation_key: NestedKey, action_key: NestedKey) -> None:
    """Refuse a ``witness`` that is not a TensorDict module reading ``observation_key`` and writing ``action_key``.

    Raises:
        TypeError: a witness that is not a ``TensorDictModuleBase``.
        ValueError: a witness whose ``in_keys`` lack ``observation_key`` or whose ``out_keys`` lack ``action_key``.
    """
    if witness is None:
        return
    if not isinstance(witness, TensorDictModuleBase):
        raise TypeError(
            "SafeCEMPlanner: witness must be a TensorDictModule policy (such as WitnessPolicy or "
            f"LinearFeedback), got {type(witness).__name__}"
        )
    ins = [unravel_key(k) for k in witness.in_keys]
    outs = [unravel_key(k) for k in witness.out_keys]
    if ins != [unravel_key(observation_key)] or unravel_key(action_key) not in outs:
        raise ValueError(
            f"SafeCEMPlanner: witness must read only observation_key {observation_key!r} and write action_key "
            f"{action_key!r}, got in_keys {list(witness.in_keys)} and out_keys {list(witness.out_keys)}"
        )


def check_proven_level(
    level, *, witness, value, value_is_cost: bool, owner: str = "SafeCEMPlanner", name: str = "proven_level"
) -> float | None:
    """``float(level)``, or ``None`` for ``None`` or NaN (nothing proven: no level constraint).

    A level ``rho*`` constrains the planner's terminal value (``V(s_H) <= rho*``) and falls back to
    the witness's action, so it needs a ``witness`` and a ``value`` that is a cost-to-go.

    Raises:
        TypeError: a level that is neither ``None`` nor a real number (``bool`` included).
        ValueError: an infinite level, or a level given to a planner without a ``witness``, without a
            ``value``, or with ``value_is_cost=False``.
    """
    if level is None:
        return None
    if isinstance(level, bool) or not isinstance(level, Real):
        raise TypeError(
            f"{owner}: {name} must be a float (the proven level rho*) or None, got {level!r}; "
            "pass a tensor as float(rho)"
        )
    level = float(level)
    if math.isnan(level):
        return None
    if math.isinf(level):
        raise ValueError(f"{owner}: {name} must be finite (or None / NaN for no level), got {level}")
    if witness is None:
        raise ValueError(
            f"{owner}: {name} needs witness: when no candidate is feasible under the level the planner "
            f"executes the witness's action; build the planner with witness=pi_w, or pass {name} None"
        )
    if value is None:
        raise ValueError(
            f"{owner}: {name} is a level of the terminal value, so it needs value (a cost-to-go); got value "
            "None: pass the value the level was proven for"
        )
    if not value_is_cost:
        raise ValueError(
            f"{owner}: {name} is a level of a cost-to-go value, got value_is_cost=False; pass the "
            "cost-to-go (value_is_cost=True)"
        )
    return level


def nonfinite_error(
    tensordict: TensorDictBase, observation_key: NestedKey, num_candidates: int, count: int
) -> Exception:
    """The error of a call in which every candidate of ``count`` batch elements has a non-finite cost.

    A ``ValueError`` naming the observation when the planner's input is itself non-finite (the
    caller's fault), else a ``RuntimeError`` pointing at the model or the value.
    """
    obs = tensordict.get(observation_key, None)
    if isinstance(obs, torch.Tensor) and not torch.isfinite(obs).all():
        return ValueError(
            f"SafeCEMPlanner: the observation {observation_key!r} given to the planner "
            "contains NaN or inf; check what produced it (the env or the caller)"
        )
    return RuntimeError(
        f"SafeCEMPlanner: every one of the {num_candidates} candidates has a "
        f"non-finite cost for {count} of {max(tensordict.batch_size.numel(), 1)} batch element(s); the "
        "model (or value function) has most likely diverged: check its predictions "
        "and its last fit."
    )


def reset_rows(env_ids, batch: torch.Size, device) -> torch.Tensor:
    """The rows of the flattened batch ``batch`` that ``env_ids`` names (:meth:`SafeCEMPlanner.reset`).

    ``env_ids`` is a bool mask ``[*B]`` (or ``[*B, 1]``), returned flat, or integer indices
    into the flattened batch, returned as they are.

    Raises:
        ValueError: for a mask of another shape, or indices outside the batch.
    """
    ids = torch.as_tensor(env_ids, device=device)
    num = batch.numel()
    if ids.dtype == torch.bool:
        if ids.shape == (*batch, 1):
            ids = ids.squeeze(-1)
        if ids.shape != batch:
            raise ValueError(
                f"SafeCEMPlanner.reset: a mask must have the batch shape {tuple(batch)}, got {tuple(ids.shape)}"
            )
        return ids.reshape(-1)
    if ids.numel() and (ids.min() < -num or ids.max() >= num):
        raise ValueError(
            f"SafeCEMPlanner.reset: env_ids must index the {num} elements of the "
            f"last batch {tuple(batch)}, got {ids.tolist()}"
        )
    return ids

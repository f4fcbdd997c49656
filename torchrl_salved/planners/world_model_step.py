"""``env._step`` of a plain TorchRL world-model env as a function on tensors, for imagined rollouts.

A TorchRL user's model-based env is typically a ``ModelBasedEnvBase`` around a
``WorldModelWrapper`` (a ``TensorDictSequential`` of ``TensorDictModule`` s: transition, then
reward). Its ``_step`` clones the input tensordict, runs each module (reading its ``in_keys``,
calling the wrapped ``nn.Module``, writing its ``out_keys``) and selects the spec keys; at a
small model size those tensordict operations cost more than the model. For such an env,
:func:`world_model_step` returns a function that does the same work on a dict of tensors:
the inputs read once, the wrapped modules called directly, and ``nn.Sequential`` / TorchRL
``MLP`` stacks of ``nn.Linear`` and plain activations run as their functional calls
(:func:`plain_sequential`; under a bf16 autocast on bf16 copies of their weights, which
measured faster than autocast's casts, ``benchmarks/planner_speed.py``). The numbers are
those of ``env._step`` (tested bit for bit in fp32).
Anything else (an overridden ``_step``, hooks, functional parameters, nested keys, modules
with options that change the call) gets ``None``, and the planner keeps ``env._step``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential, skip_existing
from torch import nn
from torch.nn.modules import module as _module_globals
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import MLP

from torchrl_salved.models.precision import bf16_autocast_active

__all__ = ["plain_sequential", "world_model_step"]

_ACTIVATIONS = {nn.SiLU: F.silu, nn.ReLU: F.relu, nn.Tanh: torch.tanh, nn.Sigmoid: torch.sigmoid}
_INPLACE = {nn.SiLU: torch._C._nn.silu_, nn.ReLU: torch.relu_, nn.Tanh: torch.tanh_, nn.Sigmoid: torch.sigmoid_}


def _no_hooks(module: nn.Module) -> bool:
    return not (module._forward_hooks or module._forward_pre_hooks)


def _no_global_hooks() -> bool:
    return not (_module_globals._global_forward_hooks or _module_globals._global_forward_pre_hooks)


def plain_sequential(module: nn.Module, num_inputs: int, bf16: bool = False):
    """``module``'s forward without autograd as a plain function, or ``None``.

    For an exact ``nn.Sequential`` (one input) or TorchRL ``MLP`` (inputs concatenated on the
    last dim; no reshaped output) of exact ``nn.Linear``, ``nn.SiLU``, ``nn.ReLU``,
    ``nn.Tanh``, ``nn.Sigmoid`` and ``nn.Identity`` layers without hooks: the same calls
    (``F.linear`` and the activations, in place on the fresh output of a product), without
    the module calls. Parameters are read now; with ``bf16`` they are copied to bfloat16,
    the input is cast to it and the output is bf16.
    """
    kind = type(module)
    if kind is MLP:
        if getattr(module, "_reshape_out", True):
            return None
    elif kind is not nn.Sequential or num_inputs != 1:
        return None
    if not _no_hooks(module):
        return None
    ops = []  # ("linear", weight, bias) or ("act", fn, in-place fn)
    for layer in module:
        if not _no_hooks(layer):
            return None
        if type(layer) is nn.Linear:
            weight, bias = layer.weight, layer.bias
            if bf16:
                weight = weight.to(torch.bfloat16)
                bias = None if bias is None else bias.to(torch.bfloat16)
            ops.append(("linear", weight, bias))
        elif type(layer) in _ACTIVATIONS:
            ops.append(("act", _ACTIVATIONS[type(layer)], _INPLACE[type(layer)]))
        elif type(layer) is not nn.Identity:
            return None
    concat = kind is MLP and num_inputs > 1

    def run(*inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, -1) if concat else inputs[0]
        fresh = concat  # x is a tensor of our own: in-place activations are safe
        if bf16 and x.dtype != torch.bfloat16:
            x, fresh = x.to(torch.bfloat16), True
        for op, a, b in ops:
            if op == "linear":
                x, fresh = F.linear(x, a, b), True
            else:
                x = b(x) if fresh else a(x)
        return x

    return run


def _plain_module(module) -> bool:
    """A ``TensorDictModule`` whose call is read in_keys -> module(*tensors) -> write out_keys."""
    kind = type(module)
    return (
        isinstance(module, TensorDictModule)
        and kind.forward is TensorDictModule.forward
        and kind._call_module is TensorDictModule._call_module
        and kind._write_to_tensordict is TensorDictModule._write_to_tensordict
        and module._kwargs is None
        and module.method is None
        and not module.method_kwargs
        and not module._get_kwargs
        and module.inplace is True
        and list(module.out_keys) == list(module.out_keys_source)
        and all(type(k) is str for k in (*module.in_keys, *module.out_keys))
        and "_" not in module.out_keys
        and _no_hooks(module)
    )


def step_keys(env) -> list:
    """The keys ``ModelBasedEnvBase._step`` selects: observation, done and reward spec keys."""
    return [*env.observation_spec.keys(), *env.full_done_spec.keys(), *env.full_reward_spec.keys()]


def world_model_step(env, start: TensorDictBase, required: list, dtypes: dict, selected: list | None = None):
    """``env._step`` on the imagined-rollout tensordict, as a function returning a dict, or ``None``.

    Args:
        env: the planner's env; only a ``ModelBasedEnvBase`` whose ``_step`` is the base
            class's, without functional parameters, whose world model is a plain
            ``TensorDictModule`` or a ``TensorDictSequential`` (``WorldModelWrapper``) of them.
        start (TensorDict): the rollout's start (the inputs must be in it, or be written by
            an earlier module; the action is set before each step).
        required (list of str): keys the planner reads from each step's output (reward,
            constraint); each must be a spec key the step returns.
        dtypes (dict): ``{key: dtype}``: outputs cast to these dtypes when they differ (a
            model run under bf16 autocast keeps fp32 states and rewards).
        selected (list, optional): :func:`step_keys` of ``env`` (a planner reads them once).

    Returns:
        callable ``(td) -> dict`` with the entries ``env._step(td)`` returns, or ``None``.
    """
    if not isinstance(env, ModelBasedEnvBase) or type(env)._step is not ModelBasedEnvBase._step:
        return None
    if getattr(env, "world_model_params", None) is not None or skip_existing() or not _no_global_hooks():
        return None
    model = env.world_model
    if isinstance(model, TensorDictSequential):
        kind = type(model)
        if (
            kind.forward is not TensorDictSequential.forward
            or kind._run_module is not TensorDictSequential._run_module
            or model.inplace not in (None, True)
            or model._select_before_return
            or model.partial_tolerant
            or not _no_hooks(model)
        ):
            return None
        modules = list(model._module_iter())
    else:
        modules = [model]
    if not all(_plain_module(m) for m in modules):
        return None
    selected = step_keys(env) if selected is None else selected
    if not all(type(k) is str for k in selected):
        return None
    present = {k for k in start.keys() if type(k) is str}
    bf16 = bf16_autocast_active(start.device.type if start.device is not None else "cpu")
    written, reads = set(), []
    calls = []
    for m in modules:
        for k in m.in_keys:
            if k not in written and k not in reads:
                reads.append(k)
        fn = plain_sequential(m.module, len(m.in_keys), bf16)
        calls.append((list(m.in_keys), list(m.out_keys), m.module if fn is None else fn))
        written.update(m.out_keys)
    if any(k not in present and k != "action" for k in reads):
        return None  # the generic step raises its own error
    if any(k not in selected or (k not in written and k not in present) for k in required):
        return None
    reads += [k for k in selected if k not in written and k not in reads and k in present]
    casts = [(k, d) for k, d in dtypes.items() if k in selected]

    def step(td: TensorDictBase) -> dict:
        get = td.get
        values = {k: get(k, None) for k in reads}
        for in_keys, out_keys, fn in calls:
            out = fn(*[values[k] for k in in_keys])
            if type(out) is torch.Tensor:  # (exact type tests first: cheaper than the ABC test)
                out = (out,)
            elif type(out) is not tuple:
                if isinstance(out, (dict, TensorDictBase)) and all(k in out for k in out_keys):
                    out = tuple(out[k] for k in out_keys)
                elif not isinstance(out, tuple):
                    out = (out,)
            if len(out) != len(out_keys):
                raise RuntimeError(
                    f"SafeCEMPlanner: a world-model module returned {len(out)} tensors for the out_keys {out_keys}"
                )
            for k, v in zip(out_keys, out):
                values[k] = v if type(v) is torch.Tensor else TensorDict.from_any(v)
        result = {k: values[k] for k in selected if values.get(k) is not None}
        for k, dtype in casts:
            v = result.get(k)
            if v is not None and v.dtype != dtype:
                result[k] = v.to(dtype)
        return result

    return step

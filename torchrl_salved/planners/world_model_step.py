"""``env._step`` of a plain TorchRL world-model env as a function on tensors, for imagined rollouts.

A TorchRL user's model-based env is typically a ``ModelBasedEnvBase`` around a
``WorldModelWrapper`` (a ``TensorDictSequential`` of ``TensorDictModule`` s: transition, then
reward). Its ``_step`` clones the input tensordict, runs each module (reading its ``in_keys``,
calling the wrapped ``nn.Module``, writing its ``out_keys``) and selects the spec keys; at a
small model size those tensordict operations cost more than the model. For such an env,
:func:`world_model_step` returns a :class:`WorldModelStep`, the same work on a dict of tensors
(an imagined rollout keeps its state in such a dict from step to step): the wrapped modules
called directly (``forward`` where the module has no hooks), and ``nn.Sequential`` / TorchRL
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

__all__ = ["WorldModelStep", "plain_sequential", "world_model_step"]

_ACTIVATIONS = {nn.SiLU: F.silu, nn.ReLU: F.relu, nn.Tanh: torch.tanh, nn.Sigmoid: torch.sigmoid}
_INPLACE = {nn.SiLU: torch._C._nn.silu_, nn.ReLU: torch.relu_, nn.Tanh: torch.tanh_, nn.Sigmoid: torch.sigmoid_}


def _no_hooks(module: nn.Module) -> bool:
    """No forward hooks, and not compiled (``module.compile()``: its call runs the compiled code)."""
    return not (module._forward_hooks or module._forward_pre_hooks or module._compiled_call_impl is not None)


def _no_global_hooks() -> bool:
    return not (_module_globals._global_forward_hooks or _module_globals._global_forward_pre_hooks)


def plain_sequential(module: nn.Module, num_inputs: int, bf16: bool = False):
    """``module``'s forward without autograd as a plain function, or ``None``.

    For an exact ``nn.Sequential`` (one input) or TorchRL ``MLP`` (inputs concatenated on the
    last dim; no reshaped output) of exact ``nn.Linear``, ``nn.SiLU``, ``nn.ReLU``,
    ``nn.Tanh``, ``nn.Sigmoid`` and ``nn.Identity`` layers without hooks: the same calls
    (the products ``F.linear`` makes, and the activations, in place on the fresh output of a
    product), without the module calls. Parameters are read now; with ``bf16`` they are
    copied to bfloat16, the input is cast to it and the output is bf16.
    """
    kind = type(module)
    if kind is MLP:
        if getattr(module, "_reshape_out", True):
            return None
    elif kind is not nn.Sequential or num_inputs != 1:
        return None
    if not _no_hooks(module):
        return None
    ops = []  # ("linear", weight, bias, weight.t()) or ("act", fn, in-place fn, None)
    for layer in module:
        if not _no_hooks(layer):
            return None
        if type(layer) is nn.Linear:
            weight, bias = layer.weight, layer.bias
            if bf16:
                weight = weight.to(torch.bfloat16)
                bias = None if bias is None else bias.to(torch.bfloat16)
            ops.append(("linear", weight, bias, weight.t()))
        elif type(layer) in _ACTIVATIONS:
            ops.append(("act", _ACTIVATIONS[type(layer)], _INPLACE[type(layer)], None))
        elif type(layer) is not nn.Identity:
            return None
    concat = kind is MLP and num_inputs > 1

    def run(*inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, -1) if concat else inputs[0]
        fresh = concat  # x is a tensor of our own: in-place activations are safe
        if bf16 and x.dtype != torch.bfloat16:
            x, fresh = x.to(torch.bfloat16), True
        # F.linear flattens a contiguous input to rows and calls addmm(bias, rows, weight.t()):
        # here once for all layers, the leading dims restored at the end
        lead = None
        if x.dim() > 2 and x.is_contiguous():
            lead, x = x.shape[:-1], x.flatten(0, -2)
        for op, a, b, t in ops:
            if op == "linear":
                x = torch.addmm(b, x, t) if b is not None and x.dim() == 2 else F.linear(x, a, b)
                fresh = True
            else:
                x = b(x) if fresh else a(x)
        return x if lead is None else x.view(*lead, x.shape[-1])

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


def _module_call(module: nn.Module):
    """``module.forward`` where ``module(...)`` would only call it (no hooks, no tracing), else ``module``."""
    plain = (
        type(module).__call__ is nn.Module.__call__
        and _no_hooks(module)
        and not (module._backward_hooks or module._backward_pre_hooks)
        and not (_module_globals._global_backward_hooks or _module_globals._global_backward_pre_hooks)
        and not torch._C._get_tracing_state()
    )
    return module.forward if plain else module


class WorldModelStep:
    """``env._step`` of a plain world-model env on tensors (made by :func:`world_model_step`).

    Calling it on a tensordict ``td`` returns the dict of tensors ``env._step(td)`` returns.
    An imagined rollout calls :meth:`values` on a dict of tensors instead, and reads only the
    :attr:`selected` keys of its result.
    """

    __slots__ = ("reads", "written", "selected", "_calls", "_casts")

    def __init__(self, reads: list, written: set, selected: list, calls: list, casts: list):
        self.reads = reads
        """The input keys the step reads: the modules' inputs, then the selected keys it passes through."""
        self.written = written
        """The keys the modules write."""
        self.selected = selected
        """The keys ``env._step`` returns (where they exist)."""
        self._calls = calls  # (in_keys, out_keys, function, returns one tensor)
        self._casts = casts  # (key, dtype) of the selected outputs to cast back

    def values(self, state: dict) -> dict:
        """One step from ``state`` (``{key: tensor}`` with at least the :attr:`reads` keys and the
        action): a new dict of ``state``'s entries with the modules' outputs written over them.
        The step's output is its :attr:`selected` entries; ``state`` is not changed."""
        values = state.copy()
        for in_keys, out_keys, fn, single in self._calls:
            out = fn(*[values[k] for k in in_keys])
            if single:
                values[out_keys[0]] = out
                continue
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
        for k, dtype in self._casts:
            v = values.get(k)
            if v is not None and v.dtype != dtype:
                values[k] = v.to(dtype)
        return values

    def __call__(self, td: TensorDictBase) -> dict:
        """``env._step(td)`` as a dict of tensors."""
        get = td.get
        values = self.values({k: get(k, None) for k in self.reads})
        return {k: values[k] for k in self.selected if values.get(k) is not None}


def world_model_step(
    env, start: TensorDictBase, required: list, dtypes: dict, selected: list | None = None
) -> WorldModelStep | None:
    """``env._step`` on the imagined-rollout tensordict as a :class:`WorldModelStep`, or ``None``.

    Args:
        env: the planner's env; only a ``ModelBasedEnvBase`` whose ``_step`` is the base
            class's, without functional parameters, whose world model is a plain
            ``TensorDictModule`` or a ``TensorDictSequential`` (``WorldModelWrapper``) of them.
        start (TensorDict): the rollout's start (the inputs must be in it, or be written by
            an earlier module; the env's action is set before each step).
        required (list of str): keys the planner reads from each step's output (reward,
            constraint); each must be a spec key the step returns.
        dtypes (dict): ``{key: dtype}``: outputs cast to these dtypes when they differ (a
            model run under bf16 autocast keeps fp32 states and rewards).
        selected (list, optional): :func:`step_keys` of ``env`` (a planner reads them once).

    Returns:
        the step, or ``None`` where it could not give the numbers of ``env._step``.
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
    if len(env.action_keys) != 1:
        return None
    action_key = env.action_keys[0]
    bf16 = bf16_autocast_active(start.device.type if start.device is not None else "cpu")
    written, reads = set(), []
    calls = []
    for m in modules:
        for k in m.in_keys:
            if k not in written and k not in reads:
                reads.append(k)
        fn = plain_sequential(m.module, len(m.in_keys), bf16)
        if fn is not None:  # one tensor out
            calls.append((list(m.in_keys), list(m.out_keys), fn, len(m.out_keys) == 1))
        else:
            calls.append((list(m.in_keys), list(m.out_keys), _module_call(m.module), False))
        written.update(m.out_keys)
    if any(k not in present and k != action_key for k in reads):
        return None  # the generic step raises its own error
    if any(k not in selected or (k not in written and k not in present) for k in required):
        return None
    reads += [k for k in selected if k not in written and k not in reads and k in present]
    casts = [(k, d) for k, d in dtypes.items() if k in selected]
    return WorldModelStep(reads, written, list(selected), calls, casts)

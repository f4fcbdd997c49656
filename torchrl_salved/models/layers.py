"""Building blocks shared by the learned models: stacked-weight ensemble MLPs and standardisers."""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_salved.models.precision import bf16_autocast_active, check_precision
from torchrl_salved.validation import check_int

__all__ = ["EnsembleLinear", "EnsembleMLP", "Standardizer"]


class Standardizer(nn.Module):
    """Per-feature standardisation ``(x - mean) / std`` with statistics kept as buffers.

    The statistics travel with ``state_dict`` and are refit with :meth:`fit` (SPEC §3: refit on
    the training data at every fit).

    Args:
        dim (int): number of features ``D``.
        min_std (float): floor on the std, so constant features do not divide by zero.

    Examples:
        >>> norm = Standardizer(2)
        >>> norm.fit(torch.tensor([[0.0, 1.0], [2.0, 1.0]]))
        >>> norm(torch.tensor([[2.0, 1.0]]))
        tensor([[1., 0.]])
    """

    def __init__(self, dim: int, min_std: float = 1e-6):
        super().__init__()
        self.min_std = float(min_std)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> None:
        """Set mean and std from ``x`` ``[M, D]`` (population std, floored at ``min_std``)."""
        x = x.reshape(-1, self.mean.shape[0]).to(self.mean)
        self.mean.copy_(x.mean(0))
        self.std.copy_(x.std(0, unbiased=False).clamp_min(self.min_std))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        buffers = self._buffers  # (planning calls this at every step: no Module.__getattr__)
        return (x - buffers["mean"]) / buffers["std"]


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps applied in one batched product: ``[E, M, I] -> [E, M, O]``.

    Weights are stacked ``[E, I, O]`` and applied with ``torch.baddbmm``, so the members never
    loop in Python. Each member's ``[I, O]`` matrix is stored column-major (the weight is the
    transpose of a contiguous ``[E, O, I]`` block; its shape, state dict and values are those
    of ``[E, I, O]``), which suits the narrow last layer (``O = 8``); the layouts are timed in
    ``benchmarks/planner_speed.py`` (results in ``benchmarks/results/planner_speed.txt``). Initialised as in PETS: truncated normal weights with
    std ``1 / (2 sqrt(I))``, zero biases.

    Examples:
        >>> layer = EnsembleLinear(3, 4, 2)
        >>> layer(torch.zeros(3, 5, 4)).shape
        torch.Size([3, 5, 2])
        >>> layer.weight.shape, layer.weight.stride()
        (torch.Size([3, 4, 2]), (8, 1, 4))
    """

    def __init__(self, num_members: int, in_features: int, out_features: int):
        super().__init__()
        weight = torch.empty(num_members, in_features, out_features)
        std = 1.0 / (2.0 * math.sqrt(in_features))
        nn.init.trunc_normal_(weight, std=std, a=-2 * std, b=2 * std)
        self.weight = nn.Parameter(weight.transpose(1, 2).contiguous().transpose(1, 2))
        self.bias = nn.Parameter(torch.zeros(num_members, 1, out_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


def _inplace_activation(activation: nn.Module):
    """The in-place form of ``activation`` (SiLU, ReLU, Tanh), or ``activation`` itself."""
    kind = type(activation)
    if kind is nn.SiLU:
        return torch._C._nn.silu_
    if kind is nn.ReLU:
        return torch.relu_
    if kind is nn.Tanh:
        return torch.tanh_
    return activation


class EnsembleMLP(nn.Module):
    """``E`` MLPs of ``depth`` hidden layers of width ``hidden``, evaluated together.

    Without autograd (``torch.no_grad()``, planning) the activations are applied in place
    and, on CPU, more than ``2 * block_rows`` rows per member go through all the layers in
    blocks of about ``block_rows`` rows, so that a block's activations stay in the cache from
    one layer to the next and no product allocates a large output. A blocked result can
    differ from an unblocked one in the last bit (the matrix-product kernels round by block
    size); the same input always gives the same numbers. The hidden layers write into
    buffers that one :meth:`inference_fn` keeps from call to call (one per layer and shape),
    so the steps of a rollout do not touch fresh memory at every product: a function from
    :meth:`inference_fn` is for one thread at a time.

    **bf16.** Without autograd, with :attr:`precision` ``"bf16"`` or under a bf16
    :func:`torch.autocast` (:func:`~torchrl_salved.models.precision.precision_context`),
    the whole network runs in bfloat16 on a bf16 copy of the weights (made once per
    :meth:`inference_fn` and remade when a parameter changes), in blocks of
    :attr:`bf16_block_rows` on CPU, and the output is returned as fp32. With autograd
    (a fit) the products follow the ambient autocast, as any torch module.

    Args:
        in_features (int): ``I``. out_features (int): ``O``.
        num_members (int): ``E``, members (1 for a single network).
        hidden (int): hidden width. Default 500 (SPEC §3).
        depth (int): hidden layers. Default 3 (SPEC §3).
        activation (type): activation class. Default ``nn.SiLU`` (swish).

    Shapes: ``[E, M, I] -> [E, M, O]``.

    Examples:
        >>> mlp = EnsembleMLP(6, 8, num_members=5, hidden=16, depth=3)
        >>> mlp(torch.zeros(5, 10, 6)).shape
        torch.Size([5, 10, 8])
        >>> mlp(torch.zeros(2, 10, 6), members=slice(3, 5)).shape  # members 3 and 4 only
        torch.Size([2, 10, 8])
        >>> len(mlp.weight_sq_norms())
        4
    """

    block_rows: int = 256
    """Rows per member of one block on CPU without autograd. At 1,600 rows x 500 wide (the
    paper configuration's dynamics; a layer's output is 3 MB per member and no longer fits
    the cache) blocking keeps each block's activations in cache (timed in
    ``benchmarks/planner_speed.py``)."""

    bf16_block_rows: int = 800
    """Rows per member of one block in the bf16 path on CPU: bf16 products gain from more rows
    than fp32 ones. In the paper configuration's planning call (the dynamics at 1,600 rows per
    member, one pass at 800; the terminal value at 8,000, in blocks) on the development CPU
    (``benchmarks/bf16_blocks.py``, medians of 4-6 interleaved calls, five runs), 800 rows took
    2.03-2.27 s against 2.36-2.50 s at 512 and 2.68-2.69 s at 256; 1,600 was faster than 800 in
    two runs (1.85 and 1.95 s against 2.07 and 2.06), as fast or slower in three (one of them
    beside a bf16 job), and one pass of the value at 8,000 was as fast as 800 or slower."""

    precision: str = "fp32"
    """Precision of the products without autograd: ``"fp32"`` (bf16 only under a bf16
    autocast) or ``"bf16"`` (always). Set by the owning model."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        num_members: int = 1,
        hidden: int = 500,
        depth: int = 3,
        activation: type[nn.Module] = nn.SiLU,
    ):
        super().__init__()
        for name, value in (("num_members", num_members), ("hidden", hidden), ("depth", depth)):
            check_int("EnsembleMLP", name, value)
        widths = [in_features] + [hidden] * depth + [out_features]
        self.layers = nn.ModuleList(EnsembleLinear(num_members, i, o) for i, o in zip(widths[:-1], widths[1:]))
        self.activation = activation()
        self.num_members = num_members

    def forward(self, x: torch.Tensor, *, members: slice | torch.Tensor | None = None) -> torch.Tensor:
        """``[E, M, I] -> [E, M, O]``, or only some members.

        Args:
            x (Tensor): ``[E', M, I]``: row block ``x[j]`` goes through the ``j``-th selected member.
            members (slice or int64 Tensor, optional): the selected members (``E'`` of them),
                as a slice of ``range(E)`` (no copy of the weights) or an index tensor (the
                weights are gathered). Default all members, ``E' = E``.

        Returns:
            Tensor ``[E', M, O]``.
        """
        return self.inference_fn()(x, members)

    def inference_fn(self, precision: str | None = None):
        """:meth:`forward` as a plain function of ``(x, members=None)``, the weights looked up now.

        For many calls in a row (a planner's imagined steps): the function skips the module
        call and the parameter lookup of :meth:`forward` and gives its numbers. It holds the
        parameter tensors themselves, so an in-place update (a fit) is seen; a layer
        replaced afterwards is not.

        Args:
            precision (str, optional): ``"bf16"`` or ``"fp32"`` for the calls without
                autograd; default :attr:`precision`. Under a bf16 autocast the function
                runs in bf16 either way.

        Returns:
            callable ``(x [E', M, I], members=None) -> [E', M, O]``.

        Examples:
            >>> mlp = EnsembleMLP(6, 8, num_members=2, hidden=16, depth=2)
            >>> run = mlp.inference_fn()
            >>> with torch.no_grad():
            ...     torch.equal(run(torch.ones(2, 3, 6)), mlp(torch.ones(2, 3, 6)))
            True
        """
        modules = self._modules  # (no Module.__getattr__: planning builds this often)
        params = [layer._parameters for layer in modules["layers"]]
        all_weights = [p["weight"] for p in params]
        all_biases = [p["bias"] for p in params]
        activation = modules["activation"]
        act = _inplace_activation(activation)
        precision = check_precision("EnsembleMLP.inference_fn", self.precision if precision is None else precision)
        device_type = all_weights[0].device.type
        on_cpu = device_type == "cpu"
        fp32_block, bf16_block = self.block_rows, self.bf16_block_rows
        low = {}  # the bf16 copy of the weights and the parameter versions it was made from
        buffers = {}  # (layer, shape, dtype) -> the hidden layers' outputs without autograd

        def bf16_params():
            versions = [t._version for t in all_weights + all_biases]
            if low.get("versions") != versions:
                low["weights"] = [w.to(torch.bfloat16) for w in all_weights]
                low["biases"] = [b.to(torch.bfloat16) for b in all_biases]
                low["versions"] = versions
            return low["weights"], low["biases"]

        autocast_on = torch.is_autocast_enabled

        def run(x: torch.Tensor, members: slice | torch.Tensor | None = None) -> torch.Tensor:
            weights, biases = all_weights, all_biases
            if torch.is_grad_enabled():
                if members is not None:
                    weights, biases = _select(weights, biases, members)
                return _forward(x, weights, biases, activation)
            low_precision = precision == "bf16" or (autocast_on(device_type) and bf16_autocast_active(device_type))
            if low_precision:
                weights, biases = bf16_params()
                x, block = x.to(torch.bfloat16), bf16_block
            else:
                block = fp32_block
            if members is not None:
                weights, biases = _select(weights, biases, members)
            rows = x.shape[1]
            if len(buffers) > 8 * len(weights):  # many shapes seen: start again
                buffers.clear()
            if rows <= 2 * block or not on_cpu:
                out = _forward(x, weights, biases, act, buffers)
            else:  # cache blocking: all the layers on one block of rows, then the next block
                parts = x.tensor_split(-(-rows // block), dim=1)
                out = torch.cat([_forward(part, weights, biases, act, buffers) for part in parts], dim=1)
            return out.float() if low_precision else out

        return run

    def weight_sq_norms(self) -> list[torch.Tensor]:
        """Per layer, ``||W||^2`` summed over all members (for per-layer weight decay)."""
        return [layer.weight.pow(2).sum() for layer in self.layers]


def _select(weights, biases, members):
    """The weights and biases of the selected members (a slice, an index tensor or all)."""
    if members is None:
        return weights, biases
    if isinstance(members, slice):
        return [w[members] for w in weights], [b[members] for b in biases]
    return [w.index_select(0, members) for w in weights], [b.index_select(0, members) for b in biases]


def _forward(x, weights, biases, act, buffers: dict | None = None) -> torch.Tensor:
    """The stacked layers on ``x [E, M, I]``, activations by ``act`` (in place without autograd).

    With ``buffers`` (no autograd) hidden layer ``i`` writes into ``buffers[i, shape, dtype]``,
    made on first use; the output is always a fresh tensor.
    """
    for i, (w, b) in enumerate(zip(weights[:-1], biases[:-1])):
        out = None
        if buffers is not None:
            shape = (x.shape[0], x.shape[1], w.shape[-1])
            key = (i, shape, x.dtype)
            out = buffers.get(key)
            if out is None:
                out = buffers[key] = x.new_empty(shape)
        x = act(torch.baddbmm(b, x, w, out=out))
    return torch.baddbmm(biases[-1], x, weights[-1])

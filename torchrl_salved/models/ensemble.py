"""The probabilistic-ensemble dynamics model of SAVED/SALVED.

Reference: Chua et al., PETS, arXiv:1805.12114 (probabilistic ensemble, App. A.1);
Thananjeyan et al., SAVED, arXiv:1905.13402; SPEC §3.

Each of the ``E`` members maps a standardised ``(s, a)`` to the mean and log-variance of a
Gaussian over the state change ``s' - s``. The members share one stacked-weight
:class:`~torchrl_salved.models.layers.EnsembleMLP`, so a forward pass over all members is a
handful of batched matrix products; :meth:`ProbabilisticEnsemble.predict_members` evaluates
one member per row (what trajectory sampling needs) without looping in Python, and
:meth:`ProbabilisticEnsemble.predict_structured` does the same for the TSinf particle layout
without sorting (both route the rows through :mod:`torchrl_salved.models.members`).
:func:`~torchrl_salved.models.ensemble_fit.fit_ensemble` (in ``ensemble_fit.py``, which imports
this module and not the other way round) fits it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_salved.models.layers import EnsembleMLP, Standardizer
from torchrl_salved.models.members import rows_by_member, tsinf_rows
from torchrl_salved.models.precision import check_precision
from torchrl_salved.validation import check_int

__all__ = [
    "ProbabilisticEnsemble",
    "gaussian_nll",
]

BOUND_PENALTY = 0.01
"""Weight of the log-variance bound penalty ``0.01 (sum max_lv - sum min_lv)`` (PETS; SPEC §3)."""


def gaussian_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Gaussian negative log-likelihood without constants, per member.

    ``(mu - y)^2 exp(-lv) + lv``, summed over the outputs and averaged over the rows
    (SPEC §3; the ``log 2 pi`` and the factor 1/2 are dropped, as in PETS).

    Args:
        mean (Tensor): ``[E, M, D_obs]`` predicted means.
        log_var (Tensor): ``[E, M, D_obs]`` predicted log-variances.
        target (Tensor): ``[E, M, D_obs]`` (or broadcastable) targets.

    Returns:
        Tensor ``[E]``: the loss of each member.

    Examples:
        >>> mean = torch.tensor([[[0.0, 1.0]]])
        >>> log_var = torch.tensor([[[0.0, math.log(2.0)]]])
        >>> gaussian_nll(mean, log_var, torch.tensor([[[1.0, 1.0]]]))  # 1 + log 2
        tensor([1.6931])
    """
    return ((mean - target).pow(2) * torch.exp(-log_var) + log_var).sum(-1).mean(-1)


def _soft_clamp(raw: torch.Tensor, max_lv: torch.Tensor, min_lv: torch.Tensor) -> torch.Tensor:
    """``max_lv - softplus(max_lv - raw)``, then ``min_lv + softplus(lv - min_lv)`` (SPEC §3)."""
    log_var = max_lv - F.softplus(max_lv - raw)
    return min_lv + F.softplus(log_var - min_lv)


class ProbabilisticEnsemble(nn.Module):
    """``E`` Gaussian networks over the state change ``s' - s``, evaluated as one stack.

    Reference: Chua et al., PETS, arXiv:1805.12114 (App. A.1); SPEC §3.

    Inputs ``(s, a)`` are standardised by a :class:`Standardizer` whose statistics are refit on
    the training data at every :func:`fit_ensemble` (they are buffers, so they travel with
    ``state_dict``). The body is an :class:`EnsembleMLP` with ``depth`` hidden swish layers
    of width ``hidden`` and ``2 D_obs`` outputs: the mean and the raw log-variance. The raw
    log-variance is soft-clamped between learned per-output bounds,
    ``lv = max_lv - softplus(max_lv - raw)``, then ``lv = min_lv + softplus(lv - min_lv)``,
    so it lies in ``(min_lv, max_lv + softplus(min_lv - max_lv))``: above ``max_lv`` by at most
    ``log(1 + e^-10.5) = 2.8e-5`` with the default bounds.

    The Adam optimiser is built here and kept as ``self.optimizer``, so its state persists
    across fits (weights are never reset, SPEC §3) and is checkpointed with
    ``model.optimizer.state_dict()`` beside ``model.state_dict()``.

    Keys when used through :meth:`tensordict_module`: in ``"observation"`` ``[*B, D_obs]`` and
    ``"action"`` ``[*B, D_act]`` (plus a member index ``[*B]`` if one is named); out
    ``"delta_mean"`` and ``"delta_log_var"``.

    Args:
        state_dim (int): ``D_obs``. 4 for Pointbot.
        action_dim (int): ``D_act``. 2 for Pointbot.
        num_members (int): ``E``, the ensemble size. Default 5 (SPEC §3).
        hidden (int): width of the hidden layers. Default 500 (SPEC §3).
        depth (int): number of hidden layers. Default 3 (SPEC §3).
        min_log_var (float): initial lower log-variance bound ``min_lv``. Default -10 (PETS).
        max_log_var (float): initial upper log-variance bound ``max_lv``. Default 0.5 (PETS).
        weight_decays (sequence of float): L2 coefficient of each of the ``depth + 1``
            layers, applied as ``decay * 0.5 * ||W||^2``. Default ``(1e-4, 2.5e-4, 2.5e-4,
            5e-4)`` at depth 3 (PETS's Pointbot/half-cheetah values; SPEC §3); at another
            depth, 1e-4 for the first layer, 5e-4 for the last, 2.5e-4 between.
        lr (float): Adam learning rate of ``self.optimizer``. Default 1e-3 (SPEC §3).
        device: torch device of the parameters. Default CPU.
        precision (str): precision of the predictions (every call without autograd:
            :meth:`predict`, :meth:`predict_members`, :meth:`predict_structured`, a forward
            under ``no_grad``): ``"fp32"`` or ``"bf16"`` (the hidden products in bfloat16,
            mean and log-variance returned as fp32; see
            :mod:`torchrl_salved.models.precision`). Under a bf16 autocast the predictions
            are bf16 either way. Fits choose their own (``fit_ensemble(precision=)``).
            Settable later through :attr:`precision`. Default ``"fp32"``.

    Raises:
        ValueError: for non-positive sizes, ``min_log_var >= max_log_var``, a
            ``weight_decays`` of the wrong length or with negative entries, ``lr <= 0``,
            or an unknown ``precision``.

    Examples:
        >>> model = ProbabilisticEnsemble(4, 2, num_members=3, hidden=8, depth=2,
        ...                               weight_decays=(0.0, 0.0, 0.0))
        >>> mean, log_var = model(torch.zeros(3, 10, 6))
        >>> mean.shape, log_var.shape
        (torch.Size([3, 10, 4]), torch.Size([3, 10, 4]))
        >>> member = torch.tensor([0, 2, 1])
        >>> model.predict_members(torch.zeros(3, 4), torch.zeros(3, 2), member)[0].shape
        torch.Size([3, 4])
    """

    in_keys = ("observation", "action")
    """Input keys when the model is used on a tensordict (:meth:`tensordict_module`)."""
    out_keys = ("delta_mean", "delta_log_var")
    """Output keys: mean and log-variance of ``s' - s``."""

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        *,
        num_members: int = 5,
        hidden: int = 500,
        depth: int = 3,
        min_log_var: float = -10.0,
        max_log_var: float = 0.5,
        weight_decays=None,
        lr: float = 1e-3,
        device=None,
        precision: str = "fp32",
    ):
        super().__init__()
        owner = "ProbabilisticEnsemble"
        self.state_dim = check_int(owner, "state_dim", state_dim)
        self.action_dim = check_int(owner, "action_dim", action_dim)
        self.num_members = check_int(owner, "num_members", num_members)
        check_int(owner, "hidden", hidden)
        check_int(owner, "depth", depth)
        if not float(min_log_var) < float(max_log_var):
            raise ValueError(f"{owner}: min_log_var must be < max_log_var, got {min_log_var!r} >= {max_log_var!r}")
        if weight_decays is None:  # SPEC §3's pattern, stretched to any depth
            weight_decays = (1e-4,) + (2.5e-4,) * (depth - 1) + (5e-4,)
        decays = tuple(float(d) for d in weight_decays)
        if len(decays) != depth + 1 or any(d < 0 or not math.isfinite(d) for d in decays):
            raise ValueError(
                f"{owner}: weight_decays must hold depth + 1 = {depth + 1} finite numbers >= 0 "
                f"(one per layer), got {tuple(weight_decays)!r}"
            )
        if not (isinstance(lr, (int, float)) and lr > 0):
            raise ValueError(f"{owner}: lr must be a number > 0, got {lr!r}")
        self.in_features = self.state_dim + self.action_dim
        self.weight_decays = decays
        self.lr = float(lr)
        self.input_norm = Standardizer(self.in_features)
        self.body = EnsembleMLP(
            self.in_features, 2 * self.state_dim, num_members=num_members, hidden=hidden, depth=depth
        )
        self.max_log_var = nn.Parameter(torch.full((self.state_dim,), float(max_log_var)))
        self.min_log_var = nn.Parameter(torch.full((self.state_dim,), float(min_log_var)))
        self.precision = precision
        self.to(device)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=self.lr)

    @property
    def device(self) -> torch.device:
        """Device of the parameters."""
        return self.max_log_var.device

    @property
    def precision(self) -> str:
        """Precision of the predictions, ``"fp32"`` or ``"bf16"`` (that of the body's products)."""
        return self.body.precision

    @precision.setter
    def precision(self, value: str) -> None:
        self.body.precision = check_precision("ProbabilisticEnsemble", value)

    # -- forward passes -------------------------------------------------------------------
    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and bounded log-variance of ``s' - s`` for each member's own rows.

        Args:
            x (Tensor): ``[E, M, D_obs + D_act]`` raw (unstandardised) ``(s, a)`` rows; member
                ``e`` evaluates ``x[e]``.

        Returns:
            ``(mean, log_var)``, each ``[E, M, D_obs]``.

        Raises:
            ValueError: if ``x`` is not ``[E, M, D_obs + D_act]``.
        """
        if x.dim() != 3 or x.shape[0] != self.num_members or x.shape[-1] != self.in_features:
            raise ValueError(
                f"ProbabilisticEnsemble.forward: x must be [E={self.num_members}, M, "
                f"{self.in_features}], got {tuple(x.shape)}; use predict() for [*B, D] inputs"
            )
        return self._heads(self._body(x))

    def _body(self, x: torch.Tensor, members: slice | torch.Tensor | None = None) -> torch.Tensor:
        """``[E', M, D_in]`` raw rows -> ``[E', M, 2 D_obs]``: mean and raw log-variance."""
        modules = self._modules  # (planning calls this at every step: no Module.__getattr__)
        return modules["body"](modules["input_norm"](x), members=members)

    def _heads(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[..., 2 D_obs] -> (mean, log_var)``, the log-variance soft-clamped (SPEC §3)."""
        d = self.state_dim
        params = self._parameters  # (no Module.__getattr__)
        return out[..., :d], _soft_clamp(out[..., d:], params["max_log_var"], params["min_log_var"])

    def _inputs(self, owner: str, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        self._check_pair(owner, states, actions)
        return torch.cat([states, actions], dim=-1)

    def _check_pair(self, owner: str, states: torch.Tensor, actions: torch.Tensor) -> None:
        if states.shape[-1:] != (self.state_dim,) or actions.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"ProbabilisticEnsemble.{owner}: states must be [*B, {self.state_dim}] and "
                f"actions [*B, {self.action_dim}], got {tuple(states.shape)} and "
                f"{tuple(actions.shape)}"
            )
        if states.shape[:-1] != actions.shape[:-1]:
            raise ValueError(
                f"ProbabilisticEnsemble.{owner}: states and actions must share the batch shape, "
                f"got {tuple(states.shape[:-1])} and {tuple(actions.shape[:-1])}"
            )

    def predict(self, states: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member's prediction for every row.

        Args:
            states (Tensor): ``[*B, D_obs]``. actions (Tensor): ``[*B, D_act]``.

        Returns:
            ``(mean, log_var)`` of ``s' - s``, each ``[E, *B, D_obs]``.

        Raises:
            ValueError: for mismatched or wrong trailing shapes.

        Examples:
            >>> model = ProbabilisticEnsemble(4, 2, num_members=2, hidden=8, depth=1,
            ...                               weight_decays=(0.0, 0.0))
            >>> model.predict(torch.zeros(7, 3, 4), torch.zeros(7, 3, 2))[0].shape
            torch.Size([2, 7, 3, 4])
        """
        x = self._inputs("predict", states, actions)
        batch = x.shape[:-1]
        flat = x.reshape(1, -1, self.in_features).expand(self.num_members, -1, -1)
        mean, log_var = self(flat)  # [E, M, D_obs]
        shape = (self.num_members, *batch, self.state_dim)
        return mean.reshape(shape), log_var.reshape(shape)

    def predict_members(
        self, states: torch.Tensor, actions: torch.Tensor, member: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The prediction of member ``member[b]`` for row ``b``, for any batch shape.

        Only the members that have rows are evaluated. When every row has the same member
        (one particle, or a stock planner that expands one start state), the rows go through
        that member directly. Otherwise the rows are grouped by member with one stable sort
        and scattered into a padded ``[E', C, D]`` block (``E'`` members with rows, ``C`` the
        largest group), so that each row goes through its own member once and no Python loop
        runs over members or rows; with equal groups (TSinf with ``P`` a multiple of ``E``)
        nothing is padded, with random members (TS1) a few percent. Counting the rows per
        member synchronises once per call on an accelerator; :meth:`predict_structured` does
        not, for the layout of TSinf particles.

        Args:
            states (Tensor): ``[*B, D_obs]``. actions (Tensor): ``[*B, D_act]``.
            member (Tensor): int64 ``[*B]``, values in ``[0, E)``.

        Returns:
            ``(mean, log_var)`` of ``s' - s``, each ``[*B, D_obs]``.

        Raises:
            ValueError: for wrong shapes or member indices outside ``[0, E)``.
            TypeError: if ``member`` is not an integer tensor.

        Examples:
            >>> model = ProbabilisticEnsemble(4, 2, num_members=2, hidden=8, depth=1,
            ...                               weight_decays=(0.0, 0.0))
            >>> s, a = torch.randn(5, 4), torch.randn(5, 2)
            >>> mean = model.predict_members(s, a, torch.tensor([1, 0, 1, 1, 0]))[0]
            >>> torch.allclose(mean[0], model.predict(s, a)[0][1, 0])
            True
        """
        x = self._inputs("predict_members", states, actions)
        batch = x.shape[:-1]
        if not isinstance(member, torch.Tensor) or member.dtype.is_floating_point or member.dtype == torch.bool:
            raise TypeError(
                f"ProbabilisticEnsemble.predict_members: member must be an int64 tensor [*B], "
                f"got {type(member).__name__} {getattr(member, 'dtype', '')}"
            )
        if member.shape != batch:
            raise ValueError(
                f"ProbabilisticEnsemble.predict_members: member must have the batch shape "
                f"{tuple(batch)} of states, got {tuple(member.shape)}"
            )
        x = x.reshape(-1, self.in_features)  # [M, D_in]
        m = member.reshape(-1).to(device=x.device, dtype=torch.int64)  # [M]
        rows = m.shape[0]
        num = self.num_members
        if rows == 0:
            empty = x.new_zeros(*batch, self.state_dim)
            return empty, empty.clone()
        out = rows_by_member(self._body, x, m, num, "ProbabilisticEnsemble.predict_members")
        return self._heads(out.reshape(*batch, 2 * self.state_dim))

    def predict_structured(self, states: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Member ``p mod E`` for particle ``p`` of the last batch dim (the TSinf layout).

        The same numbers as :meth:`predict_members` with ``member = arange(P) % E`` along the
        last batch dim (tested: the products see the same blocks), without counting or sorting
        rows and without host synchronisation: the rows are reshaped into one ``[E, R P / E,
        D]`` block (``R`` rows of particles) when ``E`` divides ``P``, scattered into the
        padded block of :meth:`predict_members` when it does not, and with fewer particles
        than members they go through members ``0..P-1`` only (one particle costs one member,
        not ``E``). A planner that knows its particle layout calls this at every imagined
        step.

        Args:
            states (Tensor): ``[*B, P, D_obs]``: the last dim is the particle.
            actions (Tensor): ``[*B, P, D_act]``.

        Returns:
            ``(mean, log_var)`` of ``s' - s``, each ``[*B, P, D_obs]``.

        Raises:
            ValueError: for mismatched or wrong trailing shapes, or no particle dim.

        Examples:
            >>> model = ProbabilisticEnsemble(4, 2, num_members=2, hidden=8, depth=1,
            ...                               weight_decays=(0.0, 0.0))
            >>> s, a = torch.randn(3, 5, 4), torch.randn(3, 5, 2)
            >>> mean = model.predict_structured(s, a)[0]  # members 0 1 0 1 0 on the 5 particles
            >>> torch.equal(mean, model.predict_members(s, a, (torch.arange(5) % 2).expand(3, 5))[0])
            True
        """
        self._check_pair("predict_structured", states, actions)
        if states.dim() < 2:
            raise ValueError(
                f"ProbabilisticEnsemble.predict_structured: states must be [*B, P, "
                f"{self.state_dim}] with a particle dim P, got {tuple(states.shape)}"
            )
        return self.structured_fn()(states, actions)

    def structured_fn(self, precision: str | None = None):
        """:meth:`predict_structured` as a plain function, the parameters looked up now.

        For many calls in a row (a planner's imagined steps): the function skips the shape
        checks, module calls and parameter lookups and gives the numbers of
        :meth:`predict_structured`. It holds the parameter tensors themselves, so an in-place
        update (a fit) is seen.

        Args:
            precision (str, optional): ``"fp32"`` or ``"bf16"``; default :attr:`precision`.

        Returns:
            callable ``(states [*B, P, D_obs], actions [*B, P, D_act]) -> (mean, log_var)``,
            each ``[*B, P, D_obs]``.

        Examples:
            >>> model = ProbabilisticEnsemble(4, 2, num_members=2, hidden=8, depth=1,
            ...                               weight_decays=(0.0, 0.0))
            >>> predict = model.structured_fn()
            >>> s, a = torch.zeros(3, 4, 4), torch.zeros(3, 4, 2)
            >>> torch.equal(predict(s, a)[0], model.predict_structured(s, a)[0])
            True
        """
        modules = self._modules  # (no Module.__getattr__: planning builds this often)
        buffers = modules["input_norm"]._buffers
        shift, scale = buffers["mean"], buffers["std"]

        def norm(x: torch.Tensor) -> torch.Tensor:  # Standardizer.forward, without a module call
            return (x - shift).div_(scale)

        run = modules["body"].inference_fn(precision)
        params = self._parameters
        max_lv, min_lv = params["max_log_var"], params["min_log_var"]
        num, d = self.num_members, self.state_dim
        d_out = 2 * d

        def predict(states: torch.Tensor, actions: torch.Tensor):
            out = tsinf_rows(run, norm, torch.cat([states, actions], dim=-1), num, d_out)
            return out[..., :d], _soft_clamp(out[..., d:], max_lv, min_lv)

        return predict

    def tensordict_module(
        self,
        *,
        member_key: str | None = "member",
        out_keys: tuple[str, str] = ("delta_mean", "delta_log_var"),
    ) -> TensorDictModule:
        """This model as a :class:`TensorDictModule` over ``("observation", "action")``.

        Args:
            member_key (str, optional): key of an int64 ``[*B]`` member index. With a key, each
                row gets its member's prediction ``[*B, D_obs]``
                (:meth:`predict_members`); with ``None``, every member's, ``[*B, E, D_obs]``
                (members as a feature dimension, so it fits a ``[*B]`` tensordict).
                Default ``"member"``.
            out_keys (tuple of str): keys of the mean and log-variance of ``s' - s``.
                Default ``("delta_mean", "delta_log_var")``.

        Returns:
            TensorDictModule: shares this model's parameters.

        Examples:
            >>> from tensordict import TensorDict
            >>> model = ProbabilisticEnsemble(4, 2, num_members=2, hidden=8, depth=1,
            ...                               weight_decays=(0.0, 0.0))
            >>> td = TensorDict(observation=torch.zeros(3, 4), action=torch.zeros(3, 2),
            ...                 member=torch.tensor([0, 1, 1]), batch_size=[3])
            >>> model.tensordict_module()(td)["delta_mean"].shape
            torch.Size([3, 4])
        """
        in_keys = list(self.in_keys)
        if member_key is None:
            return TensorDictModule(_AllMembers(self), in_keys=in_keys, out_keys=list(out_keys))
        return TensorDictModule(_OneMemberPerRow(self), in_keys=in_keys + [member_key], out_keys=list(out_keys))

    # -- training objective ---------------------------------------------------------------
    def loss(self, inputs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """The objective minimised by :func:`fit_ensemble` on one batch.

        ``sum_e NLL_e + 0.01 (sum max_lv - sum min_lv) + sum_l decay_l * 0.5 * ||W_l||^2``,
        with :func:`gaussian_nll` per member and ``||W_l||^2`` summed over members (PETS).

        Args:
            inputs (Tensor): ``[E, M, D_obs + D_act]`` raw ``(s, a)``, one batch per member.
            targets (Tensor): ``[E, M, D_obs]`` state changes ``s' - s``.

        Returns:
            Tensor ``[]``: the scalar loss.
        """
        mean, log_var = self(inputs)
        loss = gaussian_nll(mean, log_var, targets).sum()
        loss = loss + BOUND_PENALTY * (self.max_log_var.sum() - self.min_log_var.sum())
        for decay, sq_norm in zip(self.weight_decays, self.body.weight_sq_norms()):
            if decay:
                loss = loss + decay * 0.5 * sq_norm
        return loss


class _AllMembers(nn.Module):
    def __init__(self, model: ProbabilisticEnsemble):
        super().__init__()
        self.model = model

    def forward(self, states, actions):
        mean, log_var = self.model.predict(states, actions)  # [E, *B, D_obs]
        return mean.movedim(0, -2), log_var.movedim(0, -2)  # [*B, E, D_obs]


class _OneMemberPerRow(nn.Module):
    def __init__(self, model: ProbabilisticEnsemble):
        super().__init__()
        self.model = model

    def forward(self, states, actions, member):
        return self.model.predict_members(states, actions, member)

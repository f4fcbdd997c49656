"""Fitting the probabilistic ensemble: :func:`fit_ensemble` and its :class:`EnsembleFitStats`.

Reference: Chua et al., PETS, arXiv:1805.12114 (App. A.1); SPEC §3.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers import ReplayBuffer

from torchrl_salved.data.buffer import transitions
from torchrl_salved.models.ensemble import ProbabilisticEnsemble, gaussian_nll
from torchrl_salved.models.precision import check_precision, precision_context
from torchrl_salved.validation import check_float, check_int

__all__ = ["EnsembleFitStats", "fit_ensemble"]


@dataclass(frozen=True)
class EnsembleFitStats:
    """What one :func:`fit_ensemble` call did and how well the model predicts held-out rows.

    Holdout metrics are ``nan`` when nothing was held out.
    """

    train_loss: float
    """Mean over the last epoch's batches of the objective (:meth:`ProbabilisticEnsemble.loss`,
    summed over members, with penalties)."""
    holdout_mse: float
    """Mean squared error of the members' means on ``s' - s``, over members, rows, outputs."""
    holdout_nll: float
    """:func:`gaussian_nll` on the held-out rows, averaged over members."""
    holdout_rmse: tuple[float, ...]
    """Per output component, the RMS error of the members' means (over members and rows)."""
    epochs: int
    """Passes over each member's bootstrap resample."""
    epoch_losses: tuple[float, ...]
    """``train_loss`` of every epoch."""
    num_train: int
    """Rows used for training (each member draws its resample from them)."""
    num_holdout: int
    """Rows held out for the metrics."""
    steps: int
    """Optimiser steps taken."""
    seconds: float
    """Wall time of the fit."""


def _rand_ints(high: int, shape, generator, device) -> torch.Tensor:
    gen_device = generator.device if generator is not None else device
    return torch.randint(high, shape, generator=generator, device=gen_device).to(device)


def _rand_perm_rows(shape, generator, device) -> torch.Tensor:
    """``[E, M]`` independent random permutations of ``0..M-1``, one per row."""
    gen_device = generator.device if generator is not None else device
    keys = torch.rand(shape, generator=generator, device=gen_device)
    return keys.argsort(dim=-1).to(device)


def fit_ensemble(
    model: ProbabilisticEnsemble,
    data: ReplayBuffer | TensorDictBase,
    *,
    epochs: int = 5,
    batch_size: int = 32,
    holdout_frac: float = 0.1,
    generator: torch.Generator | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    progress: bool = False,
    precision: str = "fp32",
) -> EnsembleFitStats:
    """Fit the ensemble on all transitions in ``data``, continuing from its current weights.

    Reference: PETS, arXiv:1805.12114 (App. A.1); SPEC §3.

    Steps: shuffle the rows and hold out ``holdout_frac`` of them (reporting only); refit the
    input standardiser on the training rows; draw each member's bootstrap resample (one
    index tensor ``[E, M]``, with replacement); then, for every epoch, reshuffle each resample
    and take batches of ``batch_size`` rows per member, one batched Adam step for all members
    per batch. Weights and the optimiser state carry over between calls.

    Args:
        model (ProbabilisticEnsemble): the model; trained in place.
        data (ReplayBuffer or TensorDict): transitions with ``"observation"`` ``[*, D_obs]``,
            ``"action"`` ``[*, D_act]`` and ``("next", "observation")``; read through
            :func:`~torchrl_salved.data.buffer.transitions`. The target is
            ``("next", "observation") - "observation"``.
        epochs (int): passes over each resample. Default 5 (SPEC §3).
        batch_size (int): rows per member per step. Default 32 (SPEC §3).
        holdout_frac (float): fraction in ``[0, 1)`` of rows held out,
            ``int(M * holdout_frac)`` of them. Default 0.1 (SPEC §3).
        generator (torch.Generator, optional): source of the split, resamples and shuffles.
            Default: the global torch RNG.
        optimizer (torch.optim.Optimizer, optional): default ``model.optimizer`` (Adam,
            ``model.lr``), whose state persists across fits.
        progress (bool): show a tqdm bar over epochs. Default False.
        precision (str): ``"fp32"`` or ``"bf16"``: the forward pass of each training step
            under a bf16 :func:`torch.autocast` (the weights, gradients, Adam state and loss
            stay fp32; :func:`~torchrl_salved.models.precision.precision_context`). The
            holdout metrics are predictions at the model's :attr:`~ProbabilisticEnsemble.precision`.
            Default ``"fp32"``.

    Returns:
        EnsembleFitStats.

    Raises:
        ValueError: for bad options, missing keys, wrong shapes, no training rows or an
            unknown ``precision``.
        RuntimeError: if the loss becomes non-finite (the model diverged).

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> data = PointBotEnv(1, batch_size=(4,), seed=0).rollout(20)
        >>> model = ProbabilisticEnsemble(4, 2, num_members=2, hidden=16, depth=2,
        ...                               weight_decays=(0.0, 0.0, 0.0))
        >>> stats = fit_ensemble(model, data, epochs=2, generator=torch.Generator().manual_seed(0))
        >>> stats.num_train, stats.num_holdout, stats.steps
        (72, 8, 6)
    """
    owner = "fit_ensemble"
    if not isinstance(model, ProbabilisticEnsemble):
        raise TypeError(f"{owner}: model must be a ProbabilisticEnsemble, got {type(model).__name__}")
    check_int(owner, "epochs", epochs)
    check_int(owner, "batch_size", batch_size)
    check_float(owner, "holdout_frac", holdout_frac, 0.0, 1.0, high_open=True)
    check_precision(owner, precision)
    optimizer = model.optimizer if optimizer is None else optimizer
    start = time.perf_counter()

    # -- rows -----------------------------------------------------------------------------
    rows = transitions(data)
    for key in ("observation", "action", ("next", "observation")):
        if key not in rows.keys(include_nested=True):
            raise ValueError(f"{owner}: data must hold the key {key!r}; got keys {list(rows.keys(True))}")
    device = model.device
    obs = rows.get("observation").to(device=device, dtype=torch.float32)
    act = rows.get("action").to(device=device, dtype=torch.float32)
    nxt = rows.get(("next", "observation")).to(device=device, dtype=torch.float32)
    if obs.shape[-1] != model.state_dim or act.shape[-1] != model.action_dim or nxt.shape != obs.shape:
        raise ValueError(
            f"{owner}: expected observation [M, {model.state_dim}], action [M, {model.action_dim}] "
            f"and next observation like observation, got {tuple(obs.shape)}, {tuple(act.shape)}, "
            f"{tuple(nxt.shape)}"
        )
    inputs = torch.cat([obs, act], dim=-1).reshape(-1, model.in_features)  # [M, D_in]
    targets = (nxt - obs).reshape(-1, model.state_dim)  # [M, D_obs]
    total = inputs.shape[0]
    num_holdout = int(total * holdout_frac)
    num_train = total - num_holdout
    if num_train < 1:
        raise ValueError(f"{owner}: no training rows: {total} rows, holdout_frac={holdout_frac}")

    # -- split, standardiser, bootstrap -------------------------------------------------------
    perm = _rand_perm_rows((1, total), generator, device)[0]
    hold_idx, train_idx = perm[:num_holdout], perm[num_holdout:]
    x_train, y_train = inputs[train_idx], targets[train_idx]
    model.input_norm.fit(x_train)
    num = model.num_members
    boot = _rand_ints(num_train, (num, num_train), generator, device)  # [E, M_train]

    # -- epochs: one batched step for all members per batch ------------------------------------
    epoch_losses = []
    steps = 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=epochs, desc="fit_ensemble", unit="epoch")
    for epoch in range(epochs):
        order = boot.gather(1, _rand_perm_rows((num, num_train), generator, device))  # [E, M_train]
        batch_losses = []
        for first in range(0, num_train, batch_size):
            idx = order[:, first : first + batch_size]  # [E, b]
            with precision_context(precision, device):
                loss = model.loss(x_train[idx], y_train[idx])
            if not torch.isfinite(loss):
                raise RuntimeError(
                    f"{owner}: non-finite loss {loss.item()} at epoch {epoch}, step {steps}; the "
                    f"ensemble diverged (check the data for NaN/inf or lower the learning rate)"
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            steps += 1
            batch_losses.append(loss.detach())
        epoch_losses.append(float(torch.stack(batch_losses).mean()))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{epoch_losses[-1]:.4g}")
    if bar is not None:
        bar.close()

    # -- holdout metrics (reporting only) ---------------------------------------------------------
    nan = float("nan")
    holdout_mse, holdout_nll, holdout_rmse = nan, nan, (nan,) * model.state_dim
    if num_holdout > 0:
        with torch.no_grad():
            x_hold = inputs[hold_idx].expand(num, -1, -1)  # [E, M_hold, D_in]
            y_hold = targets[hold_idx]
            mean, log_var = model(x_hold)
            sq = (mean - y_hold).pow(2)  # [E, M_hold, D_obs]
            holdout_mse = float(sq.mean())
            holdout_nll = float(gaussian_nll(mean, log_var, y_hold).mean())
            holdout_rmse = tuple(float(v) for v in sq.mean(dim=(0, 1)).sqrt())
    return EnsembleFitStats(
        train_loss=epoch_losses[-1],
        holdout_mse=holdout_mse,
        holdout_nll=holdout_nll,
        holdout_rmse=holdout_rmse,
        epochs=epochs,
        epoch_losses=tuple(epoch_losses),
        num_train=num_train,
        num_holdout=num_holdout,
        steps=steps,
        seconds=time.perf_counter() - start,
    )

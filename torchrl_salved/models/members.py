"""Member routing of the ensemble: which member predicts which row, and how the rows reach it.

Reference: Chua et al., PETS, arXiv:1805.12114 (trajectory sampling: TS1 draws a member per
row and step, TSinf fixes one per particle for the whole rollout); SPEC §3.

- :func:`tsinf_members` and :func:`ts1_members` assign members;
- :func:`rows_by_member` runs each row through its own member for any assignment (rows grouped
  by member into one padded block, no Python loop over members or rows);
- :func:`tsinf_rows` does the same for the TSinf layout (member ``p mod E`` for particle ``p``
  of the last batch dim) without counting or sorting rows and without host synchronisation.

``run(block [E', C, D_in], members) -> [E', C, D_out]`` is the ensemble body evaluated on the
members ``members`` (a slice or index tensor of them, ``None`` for all).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["rows_by_member", "ts1_members", "tsinf_members", "tsinf_rows"]


def tsinf_members(num_particles: int, num_members: int, device=None) -> torch.Tensor:
    """int64 ``[P]``: member ``p mod E`` of particle ``p`` (TSinf).

    Examples:
        >>> tsinf_members(5, 2)
        tensor([0, 1, 0, 1, 0])
    """
    return torch.arange(num_particles, device=device) % num_members


def ts1_members(num_members: int, batch_shape, generator=None, device=None) -> torch.Tensor:
    """int64 ``[*B]``: a member drawn uniformly for every row (TS1), from ``generator``."""
    return torch.randint(num_members, batch_shape, generator=generator, device=device)


def rows_by_member(run: Callable, x: torch.Tensor, member: torch.Tensor, num_members: int, owner: str) -> torch.Tensor:
    """Row ``i`` of ``x [M, D_in]`` through member ``member[i]`` (int64 ``[M]``, ``M >= 1``): ``[M, D_out]``.

    Only the members that have rows are evaluated. When every row has the same member, the
    rows go through that member directly. Otherwise the rows are grouped by member with one
    stable sort and scattered into a padded ``[E', C, D_in]`` block (``E'`` members with rows,
    ``C`` the largest group); with equal groups nothing is padded. Counting the rows per member
    synchronises once on an accelerator.

    Raises:
        ValueError: for member indices outside ``[0, E)`` (the message starts with ``owner``).
    """
    m, num = member, num_members
    rows = m.shape[0]
    try:
        counts = torch.bincount(m, minlength=num)  # [E] (longer if an index >= E)
    except RuntimeError as err:  # negative indices
        raise ValueError(f"{owner}: member indices must lie in [0, {num}), got a negative one ({err})") from None
    if counts.shape[0] != num:
        raise ValueError(f"{owner}: member indices must lie in [0, {num}), got one >= {num}")
    counts = counts.tolist()  # the one host synchronisation
    active = [e for e, c in enumerate(counts) if c]  # members with rows
    if len(active) == 1:  # every row on one member: no grouping
        e = active[0]
        return run(x.unsqueeze(0), slice(e, e + 1))[0]  # [M, D_out]
    cap = max(counts)  # C, rows of the largest group
    k = len(active)
    if k < num:  # members without rows are skipped: compact the indices to 0..k-1
        lookup = torch.zeros(num, dtype=torch.int64, device=x.device)
        lookup[active] = torch.arange(k, device=x.device)
        m = lookup[m]
        counts = [counts[e] for e in active]
        contiguous = active[-1] - active[0] == k - 1
        select = slice(active[0], active[-1] + 1) if contiguous else torch.tensor(active, device=x.device)
    else:
        select = None
    order = torch.argsort(m, stable=True)  # [M], rows grouped by member
    sorted_m = m[order]
    counts_t = torch.tensor(counts, device=x.device)
    starts = torch.cumsum(counts_t, 0) - counts_t  # [E'], first sorted row of each group
    rank = torch.arange(rows, device=x.device) - starts[sorted_m]  # position in the group
    slot = torch.empty_like(m)
    slot[order] = sorted_m * cap + rank  # [M], row -> place in the padded block
    d_in = x.shape[-1]
    padded = x.new_zeros(k * cap, d_in)
    padded[slot] = x
    out = run(padded.view(k, cap, d_in), select)  # [E', C, D_out]
    return out.reshape(k * cap, out.shape[-1])[slot]  # [M, D_out]


def tsinf_rows(run: Callable, norm: Callable, x: torch.Tensor, num_members: int, d_out: int) -> torch.Tensor:
    """``x [*B, P, D_in]`` through member ``p mod E`` for particle ``p``: ``[*B, P, D_out]``.

    The numbers of :func:`rows_by_member` with :func:`tsinf_members` along the last batch dim
    (the products see the same blocks): the rows are reshaped into one ``[E, R P / E, D_in]``
    block (``R`` rows of particles) when ``E`` divides ``P``, scattered into the padded block of
    :func:`rows_by_member` when it does not, and with fewer particles than members they go
    through members ``0..P-1`` only. ``norm`` standardises a block before ``run``.
    """
    num = num_members
    d_in = x.shape[-1]
    batch = x.shape[:-1]
    if num == 1:  # every row on the one member
        return run(norm(x.view(1, -1, d_in))).view(*batch, d_out)
    P = batch[-1]
    flat = x.reshape(-1, P, d_in)  # [R, P, D_in]
    R = flat.shape[0]
    if P < num:  # particle p -> member p: members 0..P-1 only
        block = flat.transpose(0, 1).contiguous()  # [P, R, D_in]
        out = run(norm(block), slice(0, P)).transpose(0, 1)  # [R, P, D_out]
    elif P % num == 0:  # particle p = j E + e -> member e: one [E, R P / E] block
        q = P // num
        block = flat.reshape(R, q, num, d_in).permute(2, 0, 1, 3).reshape(num, R * q, d_in)
        out = run(norm(block))  # [E, R q, D_out]
        out = out.view(num, R, q, d_out).permute(1, 2, 0, 3).reshape(R, P, d_out)
    else:  # the padded [E, C] block of rows_by_member, its slots computed, not sorted
        q = -(-P // num)  # particles of member 0 per row; C = R q
        p = torch.arange(P, device=x.device)
        e = p % num  # [P], the member of each particle
        per_row = torch.div(P - e + num - 1, num, rounding_mode="floor")  # its particles per row
        r = torch.arange(R, device=x.device).unsqueeze(-1)  # [R, 1]
        slot = e * (R * q) + r * per_row + torch.div(p, num, rounding_mode="floor")
        slot = slot.reshape(-1)  # [R P], row -> place in the padded block
        padded = x.new_zeros(num * R * q, d_in)
        padded[slot] = flat.reshape(-1, d_in)
        out = run(norm(padded.view(num, R * q, d_in)))  # [E, C, D_out]
        out = out.reshape(num * R * q, d_out)[slot].reshape(R, P, d_out)
    # contiguous blocks, as in rows_by_member: products and kernels round by memory layout
    return out.reshape(*batch, d_out).contiguous()

"""The SAVED safe set: a state is safe when a stored safe state lies within a distance threshold.

Reference: Thananjeyan et al., SAVED, arXiv:1905.13402 (sampled safe set); SPEC §5.

The stored states are those of the demonstrations and of every episode that ended in the goal
(the latest ``capacity`` of them). A query state ``s`` is in the safe set when

    ``min_b sum_i (s_i - b_i)^2 <= threshold^2``,

the squared Euclidean distance in raw state units, evaluated elementwise in the states' dtype
(this formula *defines* the answer; the fast paths below reproduce it exactly). The test runs
in the planner's hot loop (8,000 terminal states against 20,000 stored states per CEM
iteration), so two exact methods are offered:

- ``"band"``: the stored states are kept sorted along their widest coordinate; queries are
  sorted along it too and cut into chunks, and each chunk is compared only with the stored
  states whose coordinate lies within ``threshold`` of the chunk's range (no other state can
  be that close). The faster one on CPU (``benchmarks/results/safe_set_speed.md``).
- ``"matmul"``: every query against every stored state, in bounded blocks.

Both compute squared distances with a matrix product, ``||q||^2 + ||b||^2 - 2 q.b`` on
coordinates centred on the stored states (so the float32 cancellation stays small even at
coordinates ~100), and bound its rounding error: a query whose nearest distance lies within
that bound of the threshold is re-checked with the direct formula. The result is therefore
identical to a brute-force ``((s - b)**2).sum(-1).min() <= threshold**2``.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.replay_buffers import ReplayBuffer

from torchrl_salved.data.buffer import DEMO_KEY, SUCCESS_KEY, transitions
from torchrl_salved.validation import check_choice, check_finite, check_int

__all__ = ["SafeSet", "safe_states"]

_BLOCK_ELEMENTS = 1 << 22
"""Largest query x stored block of squared distances held at once (16 MiB in float32)."""
_MARGIN_FACTOR = 4.0
"""Safety factor on the rounding-error bound ``(D + 2) eps (||q||^2 + max ||b||^2 + t^2)``
of the product formula against the direct one, on centred coordinates."""
_METHODS = ("auto", "band", "matmul")


def safe_states(data: ReplayBuffer | TensorDictBase, *, observation_key: str = "observation") -> torch.Tensor:
    """The states that fill the safe set: every state of the demos and of successful episodes.

    Rows are selected when ``"is_demo"`` or ``"episode_success"`` is true (the keys written by
    :func:`~torchrl_salved.data.buffer.add_episodes`); each selected row gives its
    ``observation``, and a row that ends its episode (``("next", "done")``) also gives its
    ``("next", observation)``, so an episode of ``T`` steps gives ``T + 1`` states. The order
    is the row order of :func:`~torchrl_salved.data.buffer.transitions` (oldest first), so the
    last rows are the latest states (SPEC §5 keeps the latest 20,000).

    Args:
        data (ReplayBuffer or TensorDict): the replay buffer, or a TensorDict of any batch
            shape with the keys above.
        observation_key (str): key of the states. Default ``"observation"``.

    Returns:
        Tensor ``[M, D_obs]``.

    Raises:
        KeyError: if ``data`` lacks ``"is_demo"`` or ``"episode_success"``.

    Examples:
        >>> from torchrl_salved.data import add_episodes, make_replay_buffer
        >>> from torchrl_salved.envs import collect_demonstrations
        >>> rb = make_replay_buffer(capacity=1000)
        >>> _ = add_episodes(rb, collect_demonstrations(1, num_demos=2, seed=0), is_demo=True)
        >>> safe_states(rb).shape
        torch.Size([202, 4])
    """
    rows = transitions(data)
    for key in (DEMO_KEY, SUCCESS_KEY):
        if key not in rows.keys():
            raise KeyError(
                f"safe_states: data has no {key!r} key; add episodes with "
                f"torchrl_salved.data.add_episodes, or pass the states to SafeSet.fit directly"
            )
    keep = rows[DEMO_KEY].reshape(-1) | rows[SUCCESS_KEY].reshape(-1)  # [M]
    obs = rows[observation_key]  # [M, D]
    nxt = rows["next", observation_key]  # [M, D]
    ends = rows["next", "done"].reshape(-1) if ("next", "done") in rows.keys(True) else torch.zeros_like(keep)
    pairs = torch.stack([obs, nxt], dim=1)  # [M, 2, D]: each state, then the final state
    mask = torch.stack([keep, keep & ends], dim=1)  # [M, 2]
    return pairs[mask]


class SafeSet(TensorDictModuleBase):
    """States from which the task was completed; a state is safe near one of them.

    Reference: Thananjeyan et al., SAVED, arXiv:1905.13402 (sampled safe set); SPEC §5.

    A ring buffer of the latest ``capacity`` safe states, kept in a tensor on ``device``. A query
    state is safe when ``min_b sum_i (s_i - b_i)^2 <= threshold^2`` over the stored states ``b``
    (a distance exactly equal to the threshold counts as safe). An empty safe set contains no
    state. Non-finite query states are never safe.

    As a TensorDict module it reads ``observation_key`` ``[*B, D_obs]`` and writes ``safe_key``
    bool ``[*B, 1]`` (the ``[*B, 1]`` convention of TorchRL flags such as ``"done"`` and of
    ``"violation"``); :meth:`contains` returns bool ``[*B]``.

    Args:
        capacity (int): most recent states kept. Default 20,000 (SAVED's Pointbot config).
        threshold (float): largest distance to the nearest stored state, in raw state units,
            for a state to count as safe. Default 3.0 (SAVED's Pointbot config).
        state_dim (int): ``D_obs``. Default 4 (Pointbot ``[x, y, vx, vy]``).
        observation_key (NestedKey): key read by :meth:`forward`. Default ``"observation"``.
        safe_key (NestedKey): key written by :meth:`forward`. Default ``"in_safe_set"``.
        chunk_size (int, optional): query states per block. Default 128 for ``"band"`` and
            ``2**22 // num_stored`` for ``"matmul"``.
        method (str): ``"band"``, ``"matmul"``, or ``"auto"`` (default): ``"band"`` on CPU,
            where it is the faster (``benchmarks/results/safe_set_speed.md``); ``"matmul"`` on
            other devices, where one large product beats many small ones. Both give identical
            answers.
        device (torch.device, optional): where the states live. Default CPU.
        dtype (torch.dtype, optional): dtype of the stored states. Default
            ``torch.get_default_dtype()``.

    Examples:
        >>> s = SafeSet(capacity=100, threshold=3.0)
        >>> s.add(torch.zeros(8, 4))
        >>> s.contains(torch.tensor([[3.0, 0.0, 0.0, 0.0], [3.1, 0.0, 0.0, 0.0]]))
        tensor([ True, False])
        >>> s.contains(torch.zeros(2, 3, 4)).shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        capacity: int = 20_000,
        threshold: float = 3.0,
        *,
        state_dim: int = 4,
        observation_key="observation",
        safe_key="in_safe_set",
        chunk_size: int | None = None,
        method: str = "auto",
        device=None,
        dtype: torch.dtype | None = None,
    ):
        super().__init__()
        for name, value in (("capacity", capacity), ("state_dim", state_dim)):
            check_int("SafeSet", name, value)
        if chunk_size is not None and (
            isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1
        ):
            raise ValueError(f"SafeSet: chunk_size must be None or an int >= 1, got {chunk_size!r}")
        check_finite("SafeSet", "threshold", threshold, minimum=0)
        check_choice("SafeSet", "method", method, _METHODS)
        self.capacity = capacity
        self.threshold = float(threshold)
        self.state_dim = state_dim
        self.chunk_size = chunk_size
        self.method = method
        self.in_keys = [observation_key]
        self.out_keys = [safe_key]
        dtype = torch.get_default_dtype() if dtype is None else dtype
        self.register_buffer("_storage", torch.zeros(capacity, state_dim, dtype=dtype, device=device))
        self._num_stored = 0
        self._cursor = 0  # next row of _storage to write
        self._version = 0
        self._cache = None

    # ------------------------------------------------------------------ contents
    @property
    def num_stored(self) -> int:
        """Number of states currently stored (at most ``capacity``)."""
        return self._num_stored

    def __len__(self) -> int:
        return self._num_stored

    @property
    def device(self) -> torch.device:
        """Device of the stored states."""
        return self._storage.device

    @property
    def states(self) -> torch.Tensor:
        """The stored states ``[num_stored, D_obs]``, oldest first."""
        if self._num_stored < self.capacity:
            return self._storage[: self._num_stored]
        return torch.cat([self._storage[self._cursor :], self._storage[: self._cursor]])

    def _check_states(self, states, where: str) -> torch.Tensor:
        if not isinstance(states, torch.Tensor):
            raise TypeError(f"SafeSet.{where}: states must be a Tensor, got {type(states).__name__}")
        if states.dim() < 1 or states.shape[-1] != self.state_dim:
            raise ValueError(
                f"SafeSet.{where}: states must be [*B, {self.state_dim}], got "
                f"{tuple(states.shape)}; pass observations, not transitions."
            )
        if not states.is_floating_point():
            raise TypeError(f"SafeSet.{where}: states must be a float tensor, got {states.dtype}")
        return states

    def clear(self) -> None:
        """Remove every stored state."""
        self._num_stored = 0
        self._cursor = 0
        self._version += 1

    @torch.no_grad()
    def add(self, states: torch.Tensor) -> None:
        """Store ``states`` ``[*B, D_obs]`` (flattened, in row-major order), dropping the oldest.

        Only the latest ``capacity`` states are kept: when the set is full, each new state
        overwrites the oldest one.

        Raises:
            ValueError: if ``states`` is not ``[*B, D_obs]`` or holds a non-finite value.
            TypeError: if ``states`` is not a float tensor.
        """
        states = self._check_states(states, "add").reshape(-1, self.state_dim)
        if not bool(torch.isfinite(states).all()):
            raise ValueError("SafeSet.add: states hold NaN or inf; only finite states can be safe")
        states = states.to(self._storage)
        m = states.shape[0]
        if m == 0:
            return
        if m >= self.capacity:
            self._storage.copy_(states[-self.capacity :])
            self._num_stored = self.capacity
            self._cursor = 0
        else:
            rows = (self._cursor + torch.arange(m, device=self.device)) % self.capacity
            self._storage.index_copy_(0, rows, states)
            self._num_stored = min(self._num_stored + m, self.capacity)
            self._cursor = (self._cursor + m) % self.capacity
        self._version += 1

    def fit(self, states: torch.Tensor | ReplayBuffer | TensorDictBase) -> None:
        """Replace the contents with the latest ``capacity`` of ``states`` (SPEC §5: every iteration).

        Args:
            states (Tensor or ReplayBuffer or TensorDict): states ``[*B, D_obs]``, or data from
                which :func:`safe_states` selects the demo states and those of successful
                episodes.

        Raises:
            ValueError: as :meth:`add`.
        """
        if isinstance(states, (ReplayBuffer, TensorDictBase)):
            states = safe_states(states, observation_key=self.in_keys[0])
        states = self._check_states(states, "fit")
        self.clear()
        self.add(states)

    def get_extra_state(self) -> dict:
        return {"num_stored": self._num_stored, "cursor": self._cursor}

    def set_extra_state(self, state: dict) -> None:
        self._num_stored = int(state["num_stored"])
        self._cursor = int(state["cursor"])
        self._version += 1

    # ------------------------------------------------------------------ queries
    def _resolved_method(self) -> str:
        if self.method != "auto":
            return self.method
        return "band" if self.device.type == "cpu" else "matmul"

    def _prepared(self, method: str) -> dict:
        """Stored states arranged for ``method``, rebuilt only after the contents change."""
        key = (self._version, method, self._storage.data_ptr(), self.device)
        if self._cache is not None and self._cache["key"] == key:
            return self._cache
        stored = self._storage[: self._num_stored]  # [M, D], any order
        cache = {"key": key}
        if method == "band":
            axis = int((stored.amax(0) - stored.amin(0)).argmax())
            coord, order = stored[:, axis].sort()
            scale = float(coord.abs().max())  # largest |coordinate|, for the rounding slack
            cache.update(axis=axis, coord=coord.contiguous(), stored=stored[order].contiguous(), scale=scale)
        else:
            cache.update(stored=stored.contiguous())
        self._cache = cache
        return cache

    def contains(self, states: torch.Tensor) -> torch.Tensor:
        """Whether each state is within ``threshold`` of a stored state.

        Args:
            states (Tensor): ``[*B, D_obs]`` query states, on any device.

        Returns:
            bool Tensor ``[*B]`` on the device of ``states``; all false when the set is empty.

        Raises:
            ValueError: if ``states`` is not ``[*B, D_obs]``.
            TypeError: if ``states`` is not a float tensor.

        Examples:
            >>> s = SafeSet(capacity=10, threshold=1.0)
            >>> s.contains(torch.zeros(2, 4))  # empty: nothing is safe
            tensor([False, False])
        """
        states = self._check_states(states, "contains")
        batch = states.shape[:-1]
        out_device = states.device
        if self._num_stored == 0 or states.numel() == 0:
            return torch.zeros(batch, dtype=torch.bool, device=out_device)
        with torch.no_grad():
            query = states.reshape(-1, self.state_dim).to(self._storage)  # [Q, D]
            method = self._resolved_method()
            prep = self._prepared(method)
            if method == "band":
                inside = self._contains_band(query, prep)
            else:
                inside = self._contains_matmul(query, prep)
        return inside.reshape(batch).to(out_device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``safe_key`` bool ``[*B, 1]`` for the states at ``observation_key`` ``[*B, D_obs]``."""
        inside = self.contains(tensordict.get(self.in_keys[0]))
        tensordict.set(self.out_keys[0], inside.unsqueeze(-1))
        return tensordict

    @property
    def _threshold_sq(self) -> float:
        return self.threshold * self.threshold

    def _decide(self, query: torch.Tensor, approx_min: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        """Decide each query from its approximate nearest squared distance ``[Q]``.

        Safe when ``approx <= t^2 - margin``, unsafe when ``approx > t^2 + margin``; the few
        queries in between are re-checked against every stored state with the direct formula.
        """
        t2 = self._threshold_sq
        inside = approx_min <= t2 - margin  # [Q]
        unsure = (approx_min - t2).abs() <= margin
        if bool(unsure.any()):
            idx = unsure.nonzero().squeeze(-1)
            inside[idx] = self._exact_contains(query[idx])
        return inside & torch.isfinite(query).all(-1)

    def _exact_contains(self, query: torch.Tensor) -> torch.Tensor:
        """Direct ``((q - b)**2).sum(-1).min() <= t^2`` against every stored state, in blocks."""
        stored = self._storage[: self._num_stored]
        rows = max(1, _BLOCK_ELEMENTS // (stored.shape[0] * self.state_dim))
        out = [((q[:, None, :] - stored[None]) ** 2).sum(-1).amin(-1) <= self._threshold_sq for q in query.split(rows)]
        return torch.cat(out)

    def _block_min(self, query: torch.Tensor, stored: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Approximate nearest squared distance ``[Q]`` of each query to ``stored`` ``[S, D]``.

        Returns ``(approx_min [Q], margin [Q])`` with ``|approx - direct| <= margin`` for every
        pair. Coordinates are centred on the mean of ``stored`` before the product; the
        product runs in float64 when float32 matmuls may use reduced precision (TF32/bf16).
        """
        centre = stored.mean(0)
        b = stored - centre  # [S, D]
        q = query - centre  # [Q, D]
        if q.dtype == torch.float32 and _reduced_fp32_matmul(q.device):
            b = b.double()
            q = q.double()
        b_sq = (b * b).sum(-1)  # [S]
        q_sq = (q * q).sum(-1)  # [Q]
        # Rounding of the product (in its dtype) plus that of the direct formula near t^2.
        eps, eps_direct = torch.finfo(q.dtype).eps, torch.finfo(query.dtype).eps
        margin = (_MARGIN_FACTOR * (self.state_dim + 2)) * (eps * (q_sq + b_sq.max()) + eps_direct * self._threshold_sq)
        rows = max(1, _BLOCK_ELEMENTS // q.shape[0])
        best = torch.full_like(q_sq, math.inf)
        for start in range(0, b.shape[0], rows):
            d2 = torch.addmm(b_sq[None, start : start + rows], q, b[start : start + rows].T, alpha=-2.0)
            best = torch.minimum(best, (d2 + q_sq[:, None]).amin(-1))  # [Q]
        return best.to(query.dtype), margin.to(query.dtype)

    def _contains_matmul(self, query: torch.Tensor, prep: dict) -> torch.Tensor:
        stored = prep["stored"]  # [M, D]
        rows = self.chunk_size or max(1, _BLOCK_ELEMENTS // stored.shape[0])
        approx, margin = zip(*(self._block_min(q, stored) for q in query.split(rows)))
        return self._decide(query, torch.cat(approx), torch.cat(margin))

    def _contains_band(self, query: torch.Tensor, prep: dict) -> torch.Tensor:
        coord, stored, axis = prep["coord"], prep["stored"], prep["axis"]  # [M], [M, D]
        n = query.shape[0]
        chunk = self.chunk_size or 128
        finite = torch.isfinite(query).all(-1)  # [Q]
        key = torch.where(finite, query[:, axis], math.inf)
        key, order = key.sort()  # non-finite queries last
        sorted_query = query[order]  # [Q, D]
        # Band of stored coordinates per chunk: [min - t, max + t], widened by a few ulps.
        pad = (-n) % chunk
        low = key[::chunk]  # [C]
        high = torch.cat([torch.where(key.isfinite(), key, -math.inf), key.new_full((pad,), -math.inf)])
        high = high.view(-1, chunk).amax(1)  # [C]
        slack = 1e-6 * self.threshold + 16 * torch.finfo(coord.dtype).eps * max(prep["scale"], self.threshold)
        lo = torch.searchsorted(coord, low - self.threshold - slack)
        hi = torch.searchsorted(coord, high + self.threshold + slack, right=True)
        approx = torch.full((n,), math.inf, dtype=query.dtype, device=query.device)
        margin = torch.zeros(n, dtype=query.dtype, device=query.device)
        for c, (first, last) in enumerate(zip(lo.tolist(), hi.tolist())):
            if last <= first:
                continue  # no stored state in the band: the chunk stays unsafe
            s = slice(c * chunk, (c + 1) * chunk)
            approx[s], margin[s] = self._block_min(sorted_query[s], stored[first:last])
        inside = torch.empty_like(finite)
        inside[order] = self._decide(sorted_query, approx, margin)
        return inside


def _reduced_fp32_matmul(device: torch.device) -> bool:
    """Whether float32 matrix products on ``device`` may run in TF32 or bf16."""
    try:
        if device.type == "cuda":
            return bool(torch.backends.cuda.matmul.allow_tf32)
        return torch.get_float32_matmul_precision() != "highest"
    except RuntimeError:  # mixed legacy/new precision APIs: assume the worst
        return True

"""What a certificate and a closed-loop check found, as dataclasses (JSON-ready through
``to_dict``), and the headline numbers of several certificates as a text table.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

__all__ = ["Certificate", "ClosedLoopCheck", "format_table"]


@dataclass
class Certificate:
    """What :func:`~torchrl_salved.certify.certify` found for one value: the sampled decrease
    condition and its level set.

    The numbers are plain floats/ints (:meth:`to_dict` gives them as JSON); the tensors are the
    samples themselves, for plots and for feeding failures back into training.
    """

    name: str
    """Which value (e.g. ``"salved"``, ``"saved"``)."""
    num_samples: int
    """``N``: states of the selection sample (obstacle states excluded when asked); the
    fields up to :attr:`c_star` are computed on it."""
    fraction: float
    """Fraction of the ``N`` states where ``d(x) <= 0`` holds (goal states included)."""
    fraction_outside_goal: float
    """The same, over the states outside the goal set (nan if there are none)."""
    num_exempt: int
    """States inside the goal set, exempt from the strict decrease."""
    num_failures: int
    """``F``: states outside the goal where the condition fails."""
    c_star: float
    """The verified level ``c*``, chosen on the selection sample (the certified level, if
    ``level`` was given)."""
    selection_samples: int
    """States the level was chosen on (``N``)."""
    validation_samples: int
    """``N_v``: states of the fresh validation sample, drawn independently of the selection
    sample; the fields below are computed on it (0: no validation sample, see :attr:`bound`)."""
    level_fraction: float
    """Volume fraction of the region inside ``{V <= c*}`` (sampled)."""
    num_in_level: int
    """Validation states with ``V <= c*``."""
    failures_in_level: int
    """Failing validation states with ``V <= c*``; may be > 0 for the verified ``c*`` too:
    a level picked on a lucky selection sample is caught here."""
    delta: float
    """``delta``: the bound holds with confidence ``1 - delta``."""
    bound: float
    """With confidence ``1 - delta``, the volume fraction of the region made of states in
    ``{V <= c*}`` that fail is below this: :func:`~torchrl_salved.certify.sampled_bound` of ``N_v`` and
    ``failures_in_level``. The level is fixed before the validation sample is seen, so the
    failing set is a fixed set and the ``N_v`` validation states are i.i.d. draws that land in
    it or not. NaN when a data-chosen level has no validation sample; with a given ``level``
    and no validation sample, the selection sample (independent of that level) serves."""
    draws: str
    """``"mean"`` (``E[V(x')]`` over the draws) or ``"worst"`` (the largest ``V(x')``)."""
    lam: float
    """``lambda`` used."""
    margin: str
    """The margin used (``"cost"``, ``"none"`` or ``"callable"``)."""
    margin_weight: float
    """``w`` used."""
    value_quantiles: dict[str, float]
    """``V`` over the sampled states: ``min``, ``median``, ``max`` (to read ``c*`` against)."""
    states: torch.Tensor = field(repr=False)
    """``[N, D_obs]`` the sampled states."""
    values: torch.Tensor = field(repr=False)
    """``[N]`` ``V(x)``."""
    decrease: torch.Tensor = field(repr=False)
    """``[N]`` ``d(x) = E[V(x')] - lambda V(x) + m(x)``."""
    failing_states: torch.Tensor = field(repr=False)
    """``[F, D_obs]`` the failing states (outside the goal)."""

    def to_dict(self) -> dict:
        """The scalar fields, JSON-ready (the tensors are left out)."""
        return {k: _json_ready(v) for k, v in self.__dict__.items() if not isinstance(v, torch.Tensor)}


def _json_ready(x):
    """Floats ``nan``/``inf`` as strings (also inside dicts), so the JSON stays standard."""
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


@dataclass
class ClosedLoopCheck:
    """What :func:`~torchrl_salved.certify.closed_loop_check` measured along real closed-loop trajectories."""

    name: str
    """Which value."""
    num_starts: int
    """``M`` trajectories."""
    steps: int
    """``T`` steps each."""
    tolerance: float
    """``V(x_{t+1}) <= V(x_t) + tolerance`` counts as a decrease."""
    monotone_fraction: float
    """Fraction of trajectories along which ``V`` decreases at every step (steps that start in
    the goal set exempt)."""
    step_decrease_fraction: float
    """Fraction of all non-exempt steps with a decrease."""
    goal_fraction: float
    """Fraction of trajectories that enter the goal set at some step."""
    success_fraction: float
    """Fraction whose final state is in the goal set (SPEC §1's success)."""
    violation_fraction: float
    """Fraction that visit an obstacle."""
    mean_cost: float
    """Mean sum of step costs (SPEC §1's iteration cost when ``T`` is the episode length)."""
    observations: torch.Tensor = field(repr=False)
    """``[M, T + 1, D_obs]`` the visited states."""
    values: torch.Tensor = field(repr=False)
    """``[M, T + 1]`` ``V`` along them."""

    def to_dict(self) -> dict:
        """The scalar fields, JSON-ready."""
        return {k: _json_ready(v) for k, v in self.__dict__.items() if not isinstance(v, torch.Tensor)}


def format_table(certificates: Mapping[str, Certificate]) -> str:
    """The headline numbers of several certificates as an aligned text table.

    Examples:
        >>> from torchrl_salved.certify import certificate_from_step
        >>> v = lambda s: s.pow(2).sum(-1, keepdim=True)
        >>> x = torch.tensor([[2.0, 0.0], [3.0, 0.0]])
        >>> print(format_table({"a": certificate_from_step(v, x, 0.5 * x, margin="none")}).splitlines()[0])
        value  N  holds  holds_out  failures  c_star  N_val  in_level  fail_in_level  bound
    """
    header = ("value", "N", "holds", "holds_out", "failures", "c_star", "N_val", "in_level", "fail_in_level", "bound")
    rows = [header]
    for name, c in certificates.items():
        rows.append(
            (
                name,
                str(c.num_samples),
                f"{c.fraction:.3f}",
                f"{c.fraction_outside_goal:.3f}",
                str(c.num_failures),
                f"{c.c_star:.4g}",
                str(c.validation_samples),
                f"{c.level_fraction:.3f}",
                str(c.failures_in_level),
                f"{c.bound:.2g}",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows)

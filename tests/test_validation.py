"""The shared argument checks of torchrl_salved.validation."""

import math
import re

import pytest
import torch

from torchrl_salved.validation import (
    ArgumentTypeError,
    check_choice,
    check_finite,
    check_float,
    check_int,
    check_tensor,
)


def test_check_int_types_and_bounds():
    assert check_int("f", "n", 3) == 3
    assert check_int("f", "k", 0, 0, 5) == 0
    for bad in (True, 2.0, "3", None):
        with pytest.raises(ArgumentTypeError, match="f: n must be an int >= 1"):
            check_int("f", "n", bad)
    with pytest.raises(ValueError, match=r"f: k must be >= 0 and <= 5, got 6"):
        check_int("f", "k", 6, 0, 5)
    # a wrong type is both a TypeError and a ValueError
    assert issubclass(ArgumentTypeError, TypeError) and issubclass(ArgumentTypeError, ValueError)


@pytest.mark.parametrize(
    "value, low_open, high_open, ok",
    [
        (0.0, False, False, True),
        (0.0, True, False, False),
        (1.0, False, True, False),
        (1.0, False, False, True),
        (math.nan, False, False, False),
        (0.5, True, True, True),
    ],
)
def test_check_float_intervals(value, low_open, high_open, ok):
    if ok:
        assert check_float("f", "x", value, 0.0, 1.0, low_open=low_open, high_open=high_open) == value
    else:
        interval = f"{'(' if low_open else '['}0.0, 1.0{')' if high_open else ']'}"
        with pytest.raises(ValueError, match=re.escape(f"f: x must be in {interval}")):
            check_float("f", "x", value, 0.0, 1.0, low_open=low_open, high_open=high_open)


def test_check_finite_and_choice_and_tensor():
    assert check_finite("f", "w", 2, minimum=0) == 2.0
    for bad in (math.inf, math.nan, -1.0):
        with pytest.raises(ValueError, match="f: w must be a finite number >= 0"):
            check_finite("f", "w", bad, minimum=0)
    with pytest.raises(ValueError, match="w must be a finite number > 0"):
        check_finite("f", "w", 0.0, minimum=0, strict=True)
    with pytest.raises(ArgumentTypeError):
        check_finite("f", "w", False)
    assert check_choice("f", "m", "cost", ("cost", "none")) == "cost"
    with pytest.raises(ValueError, match=r"f: m must be one of \('cost', 'none'\), got 'x'"):
        check_choice("f", "m", "x", ("cost", "none"))
    with pytest.raises(ValueError, match="must be one of"):
        check_choice("f", "m", ["unhashable"], {"cost"})
    x = torch.zeros(3, 4)
    assert check_tensor("f", "s", x, ndim=2, last_dim=4, finite=True) is x
    with pytest.raises(ValueError, match=r"f: s must be 2-dimensional and of last dim 5, got shape \(3, 4\)"):
        check_tensor("f", "s", x, ndim=2, last_dim=5)
    with pytest.raises(ValueError, match="contains NaN or inf"):
        check_tensor("f", "s", torch.tensor([math.nan]), finite=True)
    with pytest.raises(ArgumentTypeError, match="must be a Tensor"):
        check_tensor("f", "s", [1.0])

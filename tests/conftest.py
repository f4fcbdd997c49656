"""Test-wide settings: one torch thread (small networks run fastest on one core, and results
do not depend on the thread count)."""

import pytest
import torch

torch.set_num_threads(1)


def _lyapunov64(value, obs):
    """A ``LyapunovValue`` evaluated wholly in float64 (the module keeps its quadratic form in fp32)."""
    e = obs - value.goal.double()
    mat = value.net(value.standardizer(e).reshape(1, -1, value.state_dim)).reshape(-1, value.n_v, value.state_dim)
    ne = (mat @ e.unsqueeze(-1)).squeeze(-1)
    return value.s_v.double() * (value.l_l * e.pow(2).sum(-1) + ne.pow(2).sum(-1))


@pytest.fixture
def lyapunov64():
    return _lyapunov64

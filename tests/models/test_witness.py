"""The witness policy: bounded to the action box, distilled from a known feedback, decrease loss."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_salved.models import WitnessPolicy, fit_witness


def test_actions_stay_in_the_box_and_keys():
    pi = WitnessPolicy(4, torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 0.5]), hidden=8)
    with torch.no_grad():
        for p in pi.net.parameters():
            p.mul_(50.0)  # saturate the tanh
        td = pi(TensorDict(observation=torch.randn(200, 4) * 100, batch_size=[200]))
    a = td["action"]
    assert a.shape == (200, 2)
    assert bool((a[:, 0] >= -1).all() and (a[:, 0] <= 1).all() and (a[:, 1] >= -2).all() and (a[:, 1] <= 0.5).all())
    assert float(a[:, 0].abs().max()) == 1.0  # saturated: the box is reached, not left


def test_distils_a_linear_gain_within_the_box():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2048, 4, generator=gen)
    gain = torch.tensor([[-0.3, 0.0, -0.8, 0.0], [0.0, -0.3, 0.0, -0.8]])
    target = (x @ gain.T).clamp(-1, 1)
    torch.manual_seed(0)
    pi = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=32)
    stats = fit_witness(pi, x, target, epochs=60, batch_size=128, lr=3e-3, generator=gen)
    assert stats.steps == 60 * 16
    assert stats.action_mse < 1e-2


def test_decrease_loss_moves_the_witness_toward_decrease():
    # 1-D integrator x' = x + u, V = x^2, c = 1: decrease needs (x+u)^2 - x^2 + 1 <= 0.
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(1024, 1, generator=gen) * 4 + 1.5  # x in [1.5, 5.5]
    value = lambda s: s.pow(2)  # noqa: E731
    step = lambda s, a: s + a  # noqa: E731
    torch.manual_seed(0)
    pi = WitnessPolicy(1, -torch.ones(1), torch.ones(1), hidden=8)
    zero = torch.zeros(1024, 1)  # distilling "do nothing" alone never decreases V
    plain = fit_witness(pi, x, zero, epochs=5, value=value, step=step, generator=gen)
    assert plain.decrease_fraction < 0.05
    both = fit_witness(pi, x, zero, epochs=40, value=value, step=step, decrease_weight=10.0, lr=1e-2, generator=gen)
    assert both.decrease_fraction > 0.95


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"hidden": 65}, "hidden"),
        ({"action_low": torch.ones(2)}, "action_low must be < action_high"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    args = {"observation_dim": 4, "action_low": -torch.ones(2), "action_high": torch.ones(2), **kwargs}
    with pytest.raises(ValueError, match=match):
        WitnessPolicy(**args)


def test_fit_refuses_mismatched_pairs_and_missing_dynamics():
    pi = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=4)
    with pytest.raises(ValueError, match="actions must be"):
        fit_witness(pi, torch.zeros(5, 4), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="needs value and step"):
        fit_witness(pi, torch.zeros(5, 4), torch.zeros(5, 2), decrease_weight=1.0)

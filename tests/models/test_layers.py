"""EnsembleLinear, EnsembleMLP, Standardizer: layout, no-grad fast paths, member selection."""

import math

import pytest
import torch
from torch import nn

from torchrl_salved.models.layers import EnsembleLinear, EnsembleMLP, Standardizer


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny networks run fastest on one thread; the CI cores are shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_linear_weights_are_column_major_with_the_values_of_a_contiguous_init():
    torch.manual_seed(0)
    layer = EnsembleLinear(3, 5, 2)
    torch.manual_seed(0)
    expected = torch.empty(3, 5, 2)
    std = 1.0 / (2.0 * math.sqrt(5))
    nn.init.trunc_normal_(expected, std=std, a=-2 * std, b=2 * std)
    assert layer.weight.shape == (3, 5, 2) and layer.weight.stride() == (10, 1, 5)
    torch.testing.assert_close(layer.weight.detach(), expected, rtol=0, atol=0)
    # the layout survives the state dict both ways
    other = EnsembleLinear(3, 5, 2)
    other.load_state_dict({k: v.contiguous() for k, v in layer.state_dict().items()})
    assert other.weight.stride() == (10, 1, 5)
    x = torch.randn(3, 4, 5)
    torch.testing.assert_close(other(x), layer(x), rtol=0, atol=0)
    # the product is the batched x @ W + b
    torch.testing.assert_close(layer(x), x @ expected + layer.bias, rtol=1e-6, atol=1e-6)


def mlp_and_input(num_members=3, hidden=16, rows=10, activation=nn.SiLU):
    torch.manual_seed(0)
    mlp = EnsembleMLP(6, 8, num_members=num_members, hidden=hidden, depth=3, activation=activation)
    return mlp, torch.randn(num_members, rows, 6) * 3


@pytest.mark.parametrize("activation", [nn.SiLU, nn.ReLU, nn.Tanh, nn.ELU])
def test_no_grad_forward_equals_the_autograd_forward_and_keeps_the_input(activation):
    mlp, x = mlp_and_input(activation=activation)
    before = x.clone()
    with_grad = mlp(x)
    assert with_grad.requires_grad
    with torch.no_grad():
        without = mlp(x)
    torch.testing.assert_close(without, with_grad.detach(), rtol=0, atol=0)
    assert torch.equal(x, before)  # in-place activations act on fresh outputs only


def test_member_selection_by_slice_and_by_index():
    mlp, x = mlp_and_input(num_members=4)
    full = mlp(x)
    torch.testing.assert_close(mlp(x[1:3], members=slice(1, 3)), full[1:3], rtol=0, atol=0)
    picked = mlp(x[[3, 0]], members=torch.tensor([3, 0]))  # weights gathered, row-major
    torch.testing.assert_close(picked, full[[3, 0]], rtol=1e-6, atol=1e-6)


def test_inference_fn_gives_the_forward_numbers_and_sees_in_place_updates():
    mlp, x = mlp_and_input()
    run = mlp.inference_fn()
    with torch.no_grad():
        torch.testing.assert_close(run(x), mlp(x), rtol=0, atol=0)
        mlp.layers[-1].bias.add_(1.0)  # a fit updates parameters in place
        torch.testing.assert_close(run(x), mlp(x), rtol=0, atol=0)
        torch.testing.assert_close(run(x[:2], slice(0, 2)), mlp(x)[:2], rtol=0, atol=0)
    assert run(x).requires_grad  # with autograd on it records a graph, out of place


def test_cache_blocking_splits_large_batches_without_changing_the_result():
    mlp, x = mlp_and_input(num_members=2, hidden=32, rows=70)
    mlp.block_rows = 16  # 70 rows > 2 x 16: five blocks of 14
    with torch.no_grad():
        blocked = mlp(x)
        again = mlp(x)
        mlp.block_rows = 1000
        whole = mlp(x)
    assert torch.equal(blocked, again)  # deterministic
    torch.testing.assert_close(blocked, whole, rtol=1e-6, atol=1e-6)  # equal up to rounding
    assert blocked.shape == (2, 70, 8)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_reused_hidden_buffers_leave_earlier_outputs_and_numbers_alone(precision):
    """One inference_fn called on several inputs (a rollout's steps, blocks, other members): each
    output equals a fresh forward pass, and an output stays what it was after later calls."""
    mlp, x = mlp_and_input(num_members=2, hidden=32, rows=70)
    mlp.block_rows = mlp.bf16_block_rows = 16  # blocked: the blocks share the buffers
    run = mlp.inference_fn(precision)
    with torch.no_grad():
        first = run(x)
        kept = first.clone()
        second = run(x * 2.0)
        third = run(x[:1, :30], slice(1, 2))  # another shape and member
        assert torch.equal(first, kept) and not torch.equal(first, second)
        for out, inp, members in ((first, x, None), (second, x * 2.0, None), (third, x[:1, :30], slice(1, 2))):
            assert torch.equal(out, mlp.inference_fn(precision)(inp, members))


def test_standardizer_fit_and_forward():
    norm = Standardizer(2)
    norm.fit(torch.tensor([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0]]))
    torch.testing.assert_close(norm.mean, torch.tensor([2.0, 1.0]))
    torch.testing.assert_close(norm.std, torch.tensor([math.sqrt(8 / 3), 1e-6]))
    torch.testing.assert_close(norm(torch.tensor([[4.0, 1.0]])), torch.tensor([[2 / math.sqrt(8 / 3), 0.0]]))

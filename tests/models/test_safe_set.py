"""The SAVED safe set: nearest stored state within a threshold (SPEC §5)."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_salved.data import add_episodes, make_replay_buffer
from torchrl_salved.envs import PointBotEnv, collect_demonstrations
from torchrl_salved.models import safe_set as safe_set_module
from torchrl_salved.models.safe_set import SafeSet, safe_states

METHODS = ["band", "matmul"]


def _brute_force(queries, stored, threshold):
    """The defining formula, with no shortcut."""
    return ((queries[:, None, :] - stored[None]) ** 2).sum(-1).amin(-1) <= threshold**2


@pytest.fixture(scope="module")
def demos():
    return collect_demonstrations(2, num_demos=10, seed=0)


@pytest.mark.parametrize("method", METHODS)
def test_demo_states_are_safe_and_a_far_state_is_not(demos, method):
    s = SafeSet(capacity=20_000, threshold=3.0, method=method)
    s.fit(demos["observation"])
    assert len(s) == 1000
    assert s.contains(demos["observation"]).all()
    assert s.contains(demos["observation"] + torch.tensor([2.9, 0.0, 0.0, 0.0])).all()
    far = torch.tensor([[-50.0, -40.0, 0.0, 0.0], [30.0, 0.0, 0.0, 0.0]])
    assert not s.contains(far).any()


@pytest.mark.parametrize("method", METHODS)
def test_exactly_at_threshold_is_safe(method):
    # Coordinates ~100, where ||a||^2 - 2ab + ||b||^2 in float32 loses ~1e-3 to cancellation.
    s = SafeSet(capacity=10, threshold=3.0, method=method)
    s.add(torch.tensor([[-100.0, 40.0, 0.0, 0.0]]))
    queries = torch.tensor(
        [
            [-98.0, 42.0, 1.0, 0.0],  # squared distance 4 + 4 + 1 = 9 exactly: safe
            [-98.0, 42.0, 1.0, 1e-3],  # 9 + 1e-6: not safe
            [-97.0, 40.0, 0.0, 0.0],  # distance exactly 3: safe
            [-103.0, 40.0, 0.0, 1e-3],  # just beyond: not safe
        ]
    )
    assert s.contains(queries).tolist() == [True, False, True, False]


@pytest.fixture(scope="module")
def random_case():
    g = torch.Generator().manual_seed(0)
    scale, offset = torch.tensor([20.0, 15.0, 2.0, 2.0]), torch.tensor([-100.0, 40.0, 0.0, 0.0])
    stored = torch.randn(1500, 4, generator=g) * scale + offset
    uniform = torch.randn(1500, 4, generator=g) * scale + offset
    # Queries on thin shells at distance 3 +- 1e-3 of stored states: the hard cases.
    dirs = torch.nn.functional.normalize(torch.randn(1500, 4, generator=g), dim=-1)
    radius = 3.0 + (torch.rand(1500, 1, generator=g) - 0.5) * 2e-3
    queries = torch.cat([uniform, stored + dirs * radius])
    expected = _brute_force(queries, stored, 3.0)
    assert 0.2 < expected.float().mean() < 0.8  # both answers are well represented
    return stored, queries, expected


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("chunk_size", [None, 3, 37])
def test_matches_brute_force_on_random_data(random_case, method, chunk_size):
    stored, queries, expected = random_case
    s = SafeSet(capacity=1500, threshold=3.0, method=method, chunk_size=chunk_size)
    s.add(stored)
    assert torch.equal(s.contains(queries), expected)


def test_reduced_precision_matmul_path_is_still_exact(monkeypatch):
    g = torch.Generator().manual_seed(1)
    stored = torch.randn(500, 4, generator=g) * 10 - 100
    queries = stored + torch.nn.functional.normalize(torch.randn(500, 4, generator=g), dim=-1) * 3.0
    monkeypatch.setattr(safe_set_module, "_reduced_fp32_matmul", lambda device: True)
    for method in METHODS:
        s = SafeSet(capacity=500, method=method)
        s.add(stored)
        assert torch.equal(s.contains(queries), _brute_force(queries, stored, 3.0))


def test_capacity_keeps_the_latest_states():
    s = SafeSet(capacity=6, threshold=0.5)
    first = torch.arange(5.0)[:, None] * torch.tensor([10.0, 0.0, 0.0, 0.0])  # x = 0..40
    second = (torch.arange(4.0)[:, None] + 5) * torch.tensor([10.0, 0.0, 0.0, 0.0])  # x = 50..80
    s.add(first)
    s.add(second)
    assert len(s) == 6
    assert s.states[:, 0].tolist() == [30.0, 40.0, 50.0, 60.0, 70.0, 80.0]  # oldest first
    assert s.contains(torch.cat([first, second])).tolist() == [False] * 3 + [True] * 6
    s.add(torch.arange(10.0)[:, None].expand(10, 4) * 100)  # more than capacity at once
    assert s.states[:, 0].tolist() == [400.0, 500.0, 600.0, 700.0, 800.0, 900.0]


def test_fit_replaces_contents_and_empty_set_contains_nothing():
    s = SafeSet(capacity=10, threshold=1.0)
    assert not s.contains(torch.zeros(3, 4)).any()
    s.add(torch.zeros(2, 4))
    s.fit(torch.full((3, 4), 5.0))
    assert len(s) == 3
    assert s.contains(torch.tensor([[0.0] * 4, [5.0] * 4])).tolist() == [False, True]
    s.fit(torch.zeros(0, 4))
    assert len(s) == 0 and not s.contains(torch.full((1, 4), 5.0)).any()


@pytest.mark.parametrize("method", METHODS)
def test_batched_shapes_and_tensordict_output(method):
    s = SafeSet(capacity=100, threshold=3.0, method=method)
    s.add(torch.zeros(4, 4))
    states = torch.zeros(2, 3, 5, 4)
    states[1, 2, 4, 0] = 10.0
    inside = s.contains(states)
    assert inside.shape == (2, 3, 5) and inside.dtype == torch.bool
    assert inside.sum() == 29 and not inside[1, 2, 4]
    td = s(TensorDict(observation=states, batch_size=[2, 3, 5]))
    assert td["in_safe_set"].shape == (2, 3, 5, 1)
    assert torch.equal(td["in_safe_set"][..., 0], inside)
    assert s.contains(torch.zeros(0, 4)).shape == (0,)


def test_non_finite_queries_are_unsafe():
    s = SafeSet(capacity=10)
    s.add(torch.zeros(3, 4))
    queries = torch.tensor([[float("nan"), 0, 0, 0], [float("inf"), 0, 0, 0], [0.0, 0, 0, 0]])
    for method in METHODS:
        s.method = method
        assert s.contains(queries).tolist() == [False, False, True]


def test_safe_states_from_buffer_keeps_demos_and_successes(demos):
    rb = make_replay_buffer(capacity=10_000)
    add_episodes(rb, demos[:3], is_demo=True)
    failed = PointBotEnv(2, seed=0).rollout(100)  # no policy: never reaches the goal
    add_episodes(rb, failed)
    states = safe_states(rb)
    assert states.shape == (3 * 101, 4)  # 100 states + the final one per demo
    torch.testing.assert_close(states[:100], demos["observation"][0])
    torch.testing.assert_close(states[100], demos["next", "observation"][0, -1])
    s = SafeSet(capacity=250, threshold=3.0)
    s.fit(rb)
    torch.testing.assert_close(s.states, states[-250:])
    assert not s.contains(failed["next", "observation"][-1:]).any()


def test_state_dict_round_trip():
    s = SafeSet(capacity=5)
    s.add(torch.arange(7.0)[:, None].expand(7, 4) * 10)
    t = SafeSet(capacity=5)
    t.load_state_dict(s.state_dict())
    assert torch.equal(t.states, s.states)
    query = torch.tensor([[10.0] * 4, [60.0] * 4])
    assert t.contains(query).tolist() == [False, True]


def test_bad_input():
    s = SafeSet(capacity=10)
    with pytest.raises(ValueError, match=r"must be \[\*B, 4\]"):
        s.add(torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"must be \[\*B, 4\]"):
        s.contains(torch.zeros(()))
    with pytest.raises(TypeError, match="float"):
        s.contains(torch.zeros(2, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="NaN"):
        s.add(torch.full((1, 4), float("nan")))
    with pytest.raises(ValueError, match="capacity"):
        SafeSet(capacity=0)
    with pytest.raises(ValueError, match="threshold"):
        SafeSet(threshold=-1.0)
    with pytest.raises(ValueError, match="method"):
        SafeSet(method="kdtree")

"""The sampled certificate on any task: the task's coordinates, goal set and constraint test.

Known answer (Pendulum): on the upright linearisation ``z+ = A z + B u`` in ``z = (theta,
theta_dot)``, a gain ``K`` with ``A + B K`` stable and ``P = (A + BK)^T P (A + BK) + I``
(:func:`~torchrl_salved.certify.discrete_lyapunov`), ``V = s z^T P z`` decreases by exactly
``s |z|^2`` per step while the torque does not saturate (``V <= s rho_sat``,
:func:`~torchrl_salved.certify.saturation_level`). The decrease margin with the task's cost
``c = 1[z not in G]`` (``G`` Pendulum's goal box ``|theta| < 0.2, |theta_dot| < 1``) is then
``d(z) = -s |z|^2 + c(z)`` up to the pendulum's ``sin`` (``O(theta^3)``): it fails exactly outside
``G`` where ``s |z|^2 < 1``, and the verified level is the smallest ``V`` there, ``c* = s 0.2^2
(P_00 - P_01^2 / P_11)`` (on ``theta = 0.2``, at the best ``theta_dot``).
"""

import math

import pytest
import torch

from torchrl_salved.certify import (
    LinearFeedback,
    QuadraticValue,
    certify,
    certify_values,
    closed_loop_check,
    closed_loop_step,
    discrete_lyapunov,
    sample_states,
    saturation_level,
    task_region,
)
from torchrl_salved.envs import PendulumDynamicsEnv, PointBotEnv, StateCoordinates, Task, get_task
from torchrl_salved.envs.pendulum import pendulum_linear_model, to_coordinates

GAIN = torch.tensor([[-6.0, -1.5]], dtype=torch.float64)
"""``u = K z``: closed-loop eigenvalues 0.96 and 0.81 on the linearisation."""
SCALE = 10.0
"""``s``: ``V`` falls by ``s |z|^2``, more than the cost 1 once ``|z|^2 > 0.1``."""
REGION = torch.tensor([[-0.4, -1.5], [0.4, 1.5]])
"""A box of ``(theta, theta_dot)`` around upright (the torque saturates in its corners)."""


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def pendulum_loop():
    """The task, ``V(s) = s z^T P z`` on observations, the controller ``u = k_0 sin(theta) + k_1 theta_dot``."""
    a, b = pendulum_linear_model()
    p = discrete_lyapunov(a + b @ GAIN, torch.eye(2))
    quadratic = QuadraticValue(SCALE * p)

    def value(obs):
        return quadratic(to_coordinates(obs.double()))

    # linear in the observation (cos, sin, theta_dot): sin(theta) ~ theta near upright
    pi = LinearFeedback(torch.tensor([[0.0, float(GAIN[0, 0]), float(GAIN[0, 1])]]))
    return get_task("pendulum"), p, value, pi


def pendulum_certificate(**kwargs):
    task, p, value, pi = pendulum_loop()
    options = dict(
        region=REGION,
        num_samples=4096,
        in_goal=task.in_goal,
        unsafe=task.violation,
        to_states=task.state_coordinates.to_states,
        generator=gen(),
    )
    options.update(kwargs)
    return task, p, certify(value, pi, PendulumDynamicsEnv(), **options)


def test_pendulum_linear_feedback_gets_the_closed_form_verdicts():
    task, p, cert = pendulum_certificate()
    z = to_coordinates(cert.states.double())  # [N, 2]
    outside = ~task.in_goal(cert.states)
    predicted = -SCALE * z.pow(2).sum(-1) + outside.double()  # d(z) on the linearisation
    unsaturated = cert.values <= SCALE * saturation_level(p, GAIN, 2.0)
    assert int(unsaturated.sum()) > 1000
    error = (cert.decrease.double() - predicted)[unsaturated]
    assert float(error.abs().max()) < 0.05  # the pendulum's sin, O(theta^3)
    clear = unsaturated & (predicted.abs() > 0.05)
    assert torch.equal((cert.decrease <= 0)[clear], (predicted <= 0)[clear])
    # the goal box is exempt, not Pointbot's ball: every failure is outside it, inside s|z|^2 < 1
    assert cert.num_exempt == int((~outside).sum()) > 0
    fails = to_coordinates(cert.failing_states.double())
    assert bool((~task.in_goal(cert.failing_states)).all())
    assert 0.0 < cert.fraction_outside_goal < 1.0 and cert.num_failures > 0
    c_star = SCALE * 0.2**2 * float(p[0, 0] - p[0, 1] ** 2 / p[1, 1])  # 8.69
    assert c_star - 0.05 <= cert.c_star <= c_star + 0.5
    assert float(SCALE * (fails @ p.double() * fails).sum(-1).min()) >= cert.c_star


def test_pendulum_states_are_drawn_on_the_circle_in_theta_and_speed():
    task = get_task("pendulum")
    demos_like = task.state_coordinates.to_states(torch.tensor([[-3.1, -6.5], [0.0, 0.0], [3.1, 6.9]]))
    region = task_region(task, demos_like, pad=0.1)
    expected = torch.tensor([[-math.pi, -7.84], [math.pi, 8.0]])  # theta and theta_dot <= 8 clipped to the valid box
    assert torch.allclose(region, expected, atol=1e-5)
    states = sample_states(region, 2000, generator=gen(), to_states=task.state_coordinates.to_states)
    assert states.shape == (2000, 3)
    assert torch.allclose(states[:, :2].pow(2).sum(-1), torch.ones(2000), atol=1e-5)  # cos^2 + sin^2 = 1
    z = to_coordinates(states)
    assert bool(((z >= region[0] - 1e-5) & (z <= region[1] + 1e-5)).all())
    # uniform in theta: each quarter of the circle gets about a quarter of the states
    quarters = torch.histc(z[:, 0], bins=4, min=-math.pi, max=math.pi)
    assert bool((quarters > 400).all())


def test_unsafe_states_are_dropped_and_the_controller_sees_them_flagged():
    task, _, value, pi = pendulum_loop()
    fast = torch.tensor([[-0.4, -8.0], [0.4, 8.0]])  # |theta_dot| > 6 is a violation
    to_states = task.state_coordinates.to_states
    cert = certify(
        value,
        pi,
        PendulumDynamicsEnv(),
        region=fast,
        num_samples=2000,
        unsafe=task.violation,
        to_states=to_states,
        generator=gen(),
    )
    assert bool((cert.states[:, 2].abs() <= 6.0).all())
    assert cert.num_samples / 2000 == pytest.approx(12 / 16, abs=0.04)  # theta_dot uniform on [-8, 8], kept on [-6, 6]
    seen = []

    def controller(td):
        seen.append(td["violation"].reshape(-1).clone())
        return torch.zeros(td.batch_size[0], 1)

    states = to_states(torch.tensor([[0.0, 7.0], [0.0, 1.0], [0.0, -6.5]]))
    closed_loop_step(controller, PendulumDynamicsEnv(), states, unsafe=task.violation)
    assert seen[0].tolist() == [True, False, True]


def test_pointbot_is_unchanged_by_the_tasks_goal_and_constraint():
    task = get_task("pointbot2")
    env = PointBotEnv(2, noise_scale=0.05, seed=3)
    pi = LinearFeedback(torch.tensor([[-0.1, 0, -0.5, 0], [0, -0.1, 0, -0.5]]))
    values = {"norm": lambda s: s.pow(2).sum(-1, keepdim=True)}
    box = torch.tensor([[-40.0, -15.0, -2.0, -2.0], [5.0, 15.0, 2.0, 2.0]])  # holds layout 2's wall
    common = dict(region=box, num_samples=512, num_draws=3)
    before = certify_values(values, pi, env, generator=gen(), **common)["norm"]
    env = PointBotEnv(2, noise_scale=0.05, seed=3)
    after = certify_values(values, pi, env, generator=gen(), in_goal=task.in_goal, unsafe=task.violation, **common)[
        "norm"
    ]
    assert before.num_samples < 512  # the wall's states were dropped, both times
    for name in ("states", "values", "decrease", "failing_states"):
        assert torch.equal(getattr(before, name), getattr(after, name)), name
    assert before.to_dict() == after.to_dict()


def test_closed_loop_check_takes_the_tasks_goal_set():
    task, _, value, pi = pendulum_loop()
    starts = task.state_coordinates.to_states(torch.tensor([[0.3, 0.0], [-0.25, 0.5]]))
    check = closed_loop_check(value, pi, PendulumDynamicsEnv(), starts=starts, steps=40, in_goal=task.in_goal)
    assert check.goal_fraction == 1.0 and check.success_fraction == 1.0 and check.violation_fraction == 0.0
    inside = task.in_goal(check.observations)
    assert bool(inside[:, -1].all()) and not bool(inside[:, 0].any())


def test_bad_input_names_the_argument():
    task, _, value, pi = pendulum_loop()
    env = PendulumDynamicsEnv()
    with pytest.raises(ValueError, match="in_goal must be None or a callable"):
        certify(value, pi, env, region=REGION, num_samples=8, in_goal="box", to_states=task.state_coordinates.to_states)
    with pytest.raises(ValueError, match="unsafe must be None or a callable"):
        certify(value, pi, env, region=REGION, num_samples=8, unsafe=True)
    with pytest.raises(ValueError, match="in_goal must map states"):
        certify(
            value,
            pi,
            env,
            region=REGION,
            num_samples=8,
            in_goal=lambda s: s[..., 0],
            to_states=task.state_coordinates.to_states,
        )
    with pytest.raises(ValueError, match=r"to_states must map \[N, D_z\] to \[N, D_obs\]"):
        sample_states(REGION, 8, to_states=lambda z: z[0])
    with pytest.raises(ValueError, match=r"states must be \[M, 3\] observations of task 'pendulum'"):
        task_region(task, torch.zeros(5, 2))
    with pytest.raises(ValueError, match="lies outside task 'pendulum'"):
        task_region(task, task.state_coordinates.to_states(torch.tensor([[0.0, 30.0], [0.0, 31.0]])), min_pad=0.1)
    with pytest.raises(ValueError, match="a batch-locked env must have batch size"):
        from torchrl.envs import GymEnv

        closed_loop_check(value, pi, GymEnv("Pendulum-v1"), num_starts=3, steps=2)


def _coordinates(**overrides):
    fields = dict(
        name="(theta, theta_dot)",
        to_coordinates=to_coordinates,
        to_states=get_task("pendulum").state_coordinates.to_states,
        low=torch.tensor([-math.pi, -8.0]),
        high=torch.tensor([math.pi, 8.0]),
    )
    fields.update(overrides)
    return StateCoordinates(**fields)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(to_states=None), "to_states must be a callable"),
        (dict(low=torch.tensor([-1.0])), "low and high must be tensors"),
        (dict(high=torch.tensor([-4.0, 8.0])), "low < high"),
    ],
)
def test_bad_state_coordinates_name_the_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        _coordinates(**overrides)


@pytest.mark.parametrize(
    "coordinates, message",
    [
        ("theta", "state_coordinates must be None or a StateCoordinates"),
        (_coordinates(to_coordinates=lambda s: s), r"to_coordinates must map \[\*B, 3\] to \[\*B, 2\]"),
        (_coordinates(to_states=lambda z: z), r"to_states must map \[\*B, 2\] to \[\*B, 3\]"),
        (
            _coordinates(to_states=lambda z: torch.stack([z[..., 0].sin(), z[..., 0].cos(), z[..., 1]], -1)),
            "must invert each other",
        ),
    ],
)
def test_a_task_with_bad_state_coordinates_is_refused(coordinates, message):
    base = get_task("pendulum")
    fields = {name: getattr(base, name) for name in Task.__dataclass_fields__}
    with pytest.raises(ValueError, match=message):
        Task(**{**fields, "state_coordinates": coordinates})

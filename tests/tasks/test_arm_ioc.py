"""The n-link arm of continuous IOC: dynamics, the end effector by pytorch-kinematics against a
plain planar formula (value, Jacobian, Hessian), rendering."""

import pytest
import torch

from rewardgp.irl.ioc import input_derivatives
from rewardgp.tasks.arm_ioc import ArmIOC


def plain_end_effector(q, lengths, base=5.0):
    a = torch.cumsum(q, -1)
    return torch.stack([(lengths * torch.cos(a)).sum(-1), (lengths * torch.sin(a)).sum(-1)], -1) + base


def test_rollout_and_linearisation(generator):
    task = ArmIOC(links=3, horizon=4)
    starts = task.sample_starts(2, generator=generator)
    starts[:, 3:] = torch.randn(2, 3, generator=generator, dtype=torch.float64) * 0.1
    controls = task.sample_controls(2, generator=generator)
    states = task.rollout(starts, controls)

    def step(x, u):  # v += u / m; q += v (the new velocity)
        v = x[3:] + u / 100.0
        return torch.cat([x[:3] + v, v])

    x = starts[0]
    for t in range(4):
        x = step(x, controls[0, t])
        assert torch.allclose(states[0, t], x)
    A, B = task.linearize(starts, controls)
    jac = torch.func.jacrev(step, argnums=(0, 1))(starts[0], controls[0, 0])
    assert torch.allclose(A[0, 1], jac[0]) and torch.allclose(B[0, 1], jac[1])


def test_end_effector_matches_planar_kinematics_to_second_order(generator):
    task = ArmIOC(links=4, horizon=3)
    lengths = torch.full((4,), 5.0 / 4, dtype=torch.float64)
    starts = task.sample_starts(2, generator=generator)
    controls = task.sample_controls(2, generator=generator) * 5
    states = task.rollout(starts, controls)
    assert torch.allclose(task.reward_inputs(states), plain_end_effector(states[..., :4], lengths), atol=1e-6)
    inputs = input_derivatives(task, states)
    q = states[1, 2, :4]
    jac = torch.func.jacrev(plain_end_effector)(q, lengths)
    hess = torch.func.hessian(lambda q, k: plain_end_effector(q, lengths)[k], argnums=0)
    assert torch.allclose(inputs.jacobian[1, 2, :, :4], jac, atol=1e-6)
    assert torch.all(inputs.jacobian[..., 4:] == 0)  # velocities do not move the end effector
    for k in range(2):
        assert torch.allclose(inputs.hessian[1, 2, k, :4, :4], hess(q, k), atol=1e-6)


def test_reward_is_the_planes_at_the_end_effector():
    task = ArmIOC(links=2)
    z = torch.tensor([[5.0, 5.0], [3.0, 7.0]], dtype=torch.float64)
    assert torch.allclose(task.true_state_reward(z), task.plane.true_state_reward(z))
    u = torch.tensor([1.0, 2.0], dtype=torch.float64)
    assert float(task.true_control_reward(u)) == pytest.approx(-50.0)
    assert float(task.sample_reward_inputs(100).sub(5.0).norm(dim=-1).max()) <= 5.0 + 1e-6


def test_render_returns_frames():
    task = ArmIOC(links=2, horizon=3)
    start = task.sample_starts(1, generator=torch.Generator().manual_seed(0))[0]
    frames = task.render(start, torch.zeros(3, 2, dtype=torch.float64), width=64, height=48)
    assert frames.shape == (4, 48, 64, 3) and frames.dtype.name == "uint8"


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="links"):
        ArmIOC(links=0)
    with pytest.raises(ValueError, match="mass"):
        ArmIOC(mass=0.0)

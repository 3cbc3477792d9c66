import math

import pytest
import torch

from rewardgp.tasks.dmp import DMP


def euler_loop(dmp: DMP, start, goal, weights):
    """A plain semi-implicit Euler loop over the DMP equations, one joint at a time, written from
    the equations in the module docstring (not from the linear-map implementation)."""
    J, K = weights.shape
    tau, dt = dmp.duration, dmp.dt
    k_spring = dmp.alpha_z * dmp.beta_z
    positions = torch.zeros(dmp.samples, J, dtype=torch.float64)
    accelerations = torch.zeros(dmp.samples, J, dtype=torch.float64)
    for j in range(J):
        y, z = float(start[j]), 0.0
        g_f = float(start[j]) if dmp.alpha_g is not None else float(goal[j])
        for k in range(dmp.samples):
            x = math.exp(-dmp.alpha_x * k * dt / tau)
            psi = [math.exp(-float(dmp.widths[i]) * (x - float(dmp.centres[i])) ** 2) for i in range(K)]
            f = k_spring * sum(psi[i] * float(weights[j, i]) * x / float(dmp.centres[i]) for i in range(K)) / sum(psi)
            zdot = (dmp.alpha_z * (dmp.beta_z * (g_f - y) - z) + f) / tau
            positions[k, j] = y
            accelerations[k, j] = zdot / tau
            z += dt * zdot
            y += dt * z / tau
            if dmp.alpha_g is not None:
                g_f += dt * dmp.alpha_g * (float(goal[j]) - g_f) / tau
    return positions, accelerations


@pytest.mark.parametrize("alpha_g", [None, 8.0])
def test_linear_map_equals_plain_euler_loop(alpha_g, generator):
    dmp = DMP(basis=4, duration=1.5, steps=60, alpha_g=alpha_g)
    start = torch.randn(3, generator=generator, dtype=torch.float64)
    goal = torch.randn(3, generator=generator, dtype=torch.float64)
    weights = torch.randn(3, 4, generator=generator, dtype=torch.float64)
    trajectory = dmp.rollout(start, goal, weights)
    positions, accelerations = euler_loop(dmp, start, goal, weights)
    assert trajectory.positions.shape == (61, 3)
    torch.testing.assert_close(trajectory.positions, positions, atol=1e-10, rtol=0)
    torch.testing.assert_close(trajectory.accelerations, accelerations, atol=1e-8, rtol=0)
    # velocities are the finite differences of the positions (semi-implicit Euler)
    torch.testing.assert_close(
        trajectory.velocities[1:], (trajectory.positions[1:] - trajectory.positions[:-1]) / dmp.dt, atol=1e-9, rtol=0
    )


def test_batched_rollout_equals_one_at_a_time(generator):
    dmp = DMP(basis=3, alpha_g=8.0)
    start = torch.randn(5, 2, generator=generator, dtype=torch.float64)
    goal = torch.randn(5, 2, generator=generator, dtype=torch.float64)
    weights = torch.randn(5, 2, 3, generator=generator, dtype=torch.float64)
    batch = dmp.rollout(start, goal, weights)
    assert batch.positions.shape == (5, 101, 2)
    for b in range(5):
        one = dmp.rollout(start[b], goal[b], weights[b])
        torch.testing.assert_close(batch.positions[b], one.positions)
        torch.testing.assert_close(batch.accelerations[b], one.accelerations)


@pytest.mark.parametrize("duration", [1.0, 2.0])
def test_zero_weights_give_the_critically_damped_spring(duration):
    # without forcing or goal filter, y(t) = g + (y0 - g)(1 + w t) exp(-w t), w = alpha_z / (2 tau)
    dmp = DMP(basis=5, duration=duration, steps=4000)
    start, goal = torch.tensor([0.3, -1.0], dtype=torch.float64), torch.tensor([1.3, 0.5], dtype=torch.float64)
    trajectory = dmp.rollout(start, goal, torch.zeros(2, 5, dtype=torch.float64))
    t = dmp.times[:, None]
    omega = dmp.alpha_z / (2 * duration)
    closed = goal + (start - goal) * (1 + omega * t) * torch.exp(-omega * t)
    closed_acc = (goal - start) * omega**2 * (1 - omega * t) * torch.exp(-omega * t)
    torch.testing.assert_close(trajectory.positions, closed, atol=5e-3, rtol=0)
    torch.testing.assert_close(trajectory.accelerations, closed_acc, atol=0.02 * omega**2, rtol=0)
    # and the error shrinks with the step (first-order method)
    coarse = DMP(basis=5, duration=duration, steps=400).rollout(start, goal, torch.zeros(2, 5, dtype=torch.float64))
    error_fine = (trajectory.positions[::10] - closed[::10]).abs().max()
    error_coarse = (coarse.positions - closed[::10]).abs().max()
    assert 5 < error_coarse / error_fine < 20


def test_goal_filter_starts_smoothly():
    plain = DMP(basis=5).rollout(torch.zeros(1), torch.ones(1), torch.zeros(1, 5, dtype=torch.float64))
    filtered = DMP(basis=5, alpha_g=8.0).rollout(torch.zeros(1), torch.ones(1), torch.zeros(1, 5, dtype=torch.float64))
    assert plain.accelerations[0, 0] == pytest.approx(25.0 * 6.25)  # the spring's jump at the start
    assert filtered.accelerations[0, 0] == 0.0
    assert (filtered.positions[1:] >= 0).all() and (filtered.positions <= 1 + 1e-12).all()  # no overshoot


def test_reaches_its_goal_with_any_weights(generator):
    dmp = DMP(basis=6, duration=1.0, steps=100, alpha_g=8.0, horizon=5.0)
    start = torch.randn(4, generator=generator, dtype=torch.float64)
    goal = torch.randn(4, generator=generator, dtype=torch.float64)
    weights = 2 * torch.randn(4, 6, generator=generator, dtype=torch.float64)
    trajectory = dmp.rollout(start, goal, weights)
    assert trajectory.positions.shape == (501, 4)
    torch.testing.assert_close(trajectory.positions[0], start)
    torch.testing.assert_close(trajectory.positions[-1], goal, atol=1e-6, rtol=0)
    torch.testing.assert_close(trajectory.velocities[-1], torch.zeros(4, dtype=torch.float64), atol=1e-5, rtol=0)
    # the forcing term moves the path away from the plain one in between
    plain = dmp.rollout(start, goal, torch.zeros_like(weights))
    assert (trajectory.positions - plain.positions).abs().max() > 0.1


def test_weights_are_shifts_of_the_equilibrium():
    # weights are in the joint's unit: with a stiff spring, constant weights c move the joint
    # to about c while the basis functions are active, and the forcing has faded at the end
    dmp = DMP(basis=5, duration=1.0, steps=4000, alpha_z=400.0)
    trajectory = dmp.rollout(torch.zeros(1), torch.zeros(1), torch.full((1, 5), 0.5, dtype=torch.float64))
    active = trajectory.positions[(dmp.times > 0.05) & (dmp.times < 0.6), 0]
    assert active.min() > 0.5 * 0.7 and active.max() < 0.5 * 1.1
    assert abs(float(trajectory.positions[-1, 0])) < 0.5 * 0.1


def test_time_scaling_invariance(generator):
    # the same DMP twice as slow, sampled at twice the steps, follows the same path
    start = torch.randn(2, generator=generator, dtype=torch.float64)
    goal = torch.randn(2, generator=generator, dtype=torch.float64)
    weights = torch.randn(2, 5, generator=generator, dtype=torch.float64)
    fast = DMP(duration=1.0, steps=100, alpha_g=8.0).rollout(start, goal, weights)
    slow = DMP(duration=2.0, steps=100, alpha_g=8.0).rollout(start, goal, weights)
    torch.testing.assert_close(slow.positions, fast.positions)
    torch.testing.assert_close(slow.accelerations, fast.accelerations / 4)


def test_dtype_and_gradient_follow_the_weights(generator):
    dmp = DMP(basis=3)
    weights = torch.randn(2, 3, generator=generator, dtype=torch.float32, requires_grad=True)
    trajectory = dmp.rollout(torch.zeros(2), torch.ones(2), weights)
    assert trajectory.positions.dtype == torch.float32
    trajectory.positions[-1].sum().backward()
    assert weights.grad is not None and weights.grad.abs().sum() > 0
    w64 = torch.randn(2, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w: dmp.rollout(torch.zeros(2), torch.ones(2), w).accelerations, (w64,))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"basis": 0}, "basis"),
        ({"steps": 0}, "steps"),
        ({"duration": -1.0}, "duration"),
        ({"alpha_g": 0.0}, "alpha_g"),
        ({"steps": 10}, "unstable"),
        ({"horizon": 1.005}, "horizon"),
        ({"last_centre": 1.5}, "last_centre"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DMP(**kwargs)


def test_bad_rollout_inputs():
    dmp = DMP(basis=3)
    with pytest.raises(ValueError, match="weights must have shape"):
        dmp.rollout(torch.zeros(2), torch.zeros(2), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="broadcast"):
        dmp.rollout(torch.zeros(3), torch.zeros(2), torch.zeros(2, 3))

"""The plane of continuous IOC: dynamics, the true reward, the features, the discretised MDP."""

import math

import pytest
import torch

from rewardgp.tasks.plane import Plane, gaussian_bumps


def test_rollout_and_linearisation(generator):
    task = Plane(horizon=5)
    starts = task.sample_starts(3, generator=generator)
    controls = task.sample_controls(3, generator=generator)
    states = task.rollout(starts, controls)
    x = starts.clone()
    for t in range(5):  # x_t = x_{t-1} + u_t, by a plain loop
        x = x + controls[:, t]
        assert torch.allclose(states[:, t], x)
    A, B = task.linearize(starts, controls)
    jac = torch.func.jacrev(lambda x, u: x + u, argnums=(0, 1))(starts[0], controls[0, 0])
    assert torch.equal(A[0, 0], jac[0]) and torch.equal(B[0, 0], jac[1])


def test_true_reward_is_the_flower_pattern():
    task = Plane()
    centre = torch.tensor([5.0, 5.0], dtype=torch.float64)
    pits = torch.tensor([[3.0, 3.0], [7.0, 3.0], [3.0, 7.0], [7.0, 7.0]], dtype=torch.float64)
    plain = 10 * math.exp(0) - 15 * 4 * math.exp(-0.5 * 8.0)  # each pit is sqrt(8) from the centre
    assert float(task.true_state_reward(centre)) == pytest.approx(plain)
    at_pit = float(task.true_state_reward(pits[0]))
    expected = 10 * math.exp(-0.5 * 8) - 15 * (1 + 2 * math.exp(-0.5 * 16) + math.exp(-0.5 * 32))
    assert at_pit == pytest.approx(expected)
    u = torch.tensor([0.3, -0.4], dtype=torch.float64)
    assert float(task.true_control_reward(u)) == pytest.approx(-40 * 0.25)


def test_grid_features_contain_the_true_reward():
    task = Plane()
    grid = task.grid_centres()
    assert grid.shape == (25, 2)
    assert torch.allclose(grid[:5, 0], torch.tensor([1.0, 3.0, 5.0, 7.0, 9.0], dtype=torch.float64))
    w = torch.zeros(25, dtype=torch.float64)
    w[12] = 10.0
    for i in (6, 8, 16, 18):
        w[i] = -15.0
    z = task.sample_starts(50, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(task.state_features(z) @ w, task.true_state_reward(z))
    # The bumps' Hessian stays exact on a centre (a sum of squares, not a clamped expansion).
    hess = torch.func.hessian(lambda p: gaussian_bumps(p, grid[:1], 1.0).sum())(grid[0])
    assert torch.allclose(hess, -torch.eye(2, dtype=torch.float64))


def test_samples_lie_in_the_square_and_the_bounds(generator):
    task = Plane()
    assert bool(((task.sample_starts(100, generator=generator) >= 0) & (task.sample_starts(100) <= 10)).all())
    assert float(task.sample_controls(20, generator=generator).abs().max()) < task.control_bound


def test_discretised_plane_is_a_valid_mdp_with_exact_bilinear_weights():
    task = Plane(horizon=4)
    d = task.discretize(cells=6, action_cells=3)
    assert d.mdp.num_states == 36 and d.mdp.num_actions == 9
    assert torch.allclose(d.mdp.probabilities.sum(-1), torch.ones(36, 9, dtype=torch.float64))
    points = torch.rand(20, 2, dtype=torch.float64) * (d.ticks[-1] - d.ticks[0]) + d.ticks[0]
    index, weight = d.state_weights(points)
    # Bilinear weights reproduce any affine function of the position exactly.
    f = d.states @ torch.tensor([0.7, -1.3], dtype=torch.float64) + 2.0
    assert torch.allclose((f[index] * weight).sum(-1), points @ torch.tensor([0.7, -1.3], dtype=torch.float64) + 2.0)
    assert d.features.shape == (36, 9, 26)


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="horizon"):
        Plane(horizon=0)
    with pytest.raises(ValueError, match="cells"):
        Plane().discretize(cells=1)

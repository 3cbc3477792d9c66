"""MaxEnt IRL recovers a reward that is linear in the features."""

import pytest
import torch

from rewardgp.irl.demonstrations import sample_demonstrations
from rewardgp.irl.maxent import DEFAULT_L2, maxent_irl, stopping_tolerances
from rewardgp.irl.mdp import random_mdp
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import soft_value_iteration, state_visitation


def test_maxent_recovers_a_linear_reward_and_its_gradient_vanishes(generator):
    mdp = random_mdp(30, 4, branch_factor=3, discount=0.9, generator=generator)
    features = torch.randn(30, 3, generator=generator, dtype=torch.float64)
    w_true = torch.tensor([2.0, -1.0, 0.5], dtype=torch.float64)
    true = features @ w_true
    expert = soft_value_iteration(mdp, true).policy
    demos = sample_demonstrations(mdp, expert, num_trajectories=300, horizon=10, generator=generator)
    result = maxent_irl(mdp, features, demos)
    assert result.optimization.converged
    cosine = float(result.weights @ w_true / (result.weights.norm() * w_true.norm()))
    assert cosine > 0.95
    evd = float(expected_value_difference(mdp, true, result.reward))
    baseline = float(expected_value_difference(mdp, true, torch.zeros(30, dtype=torch.float64)))
    assert evd < 0.1 * baseline
    # At the optimum of the penalised likelihood F^T (mu_s - D) = l2 w (DEFAULT_L2, a Gaussian prior).
    tight = maxent_irl(mdp, features, demos, tolerance_change=1e-12, tolerance=1e-12)
    policy = soft_value_iteration(mdp, tight.reward).policy
    d = state_visitation(mdp, policy, initial=demos.start_weights(mdp))
    gradient = features.T @ (demos.state_action_counts(mdp).sum(-1) - d)
    assert (gradient - DEFAULT_L2 * tight.weights).abs().max() < 1e-4
    assert DEFAULT_L2 * tight.weights.abs().max() > 1e-2  # the prior is in force
    # The default stop (1e-8 nats per step) is that optimum to far below the weights' posterior
    # spread (about 1 / sqrt(3000 steps) here).
    assert (result.weights - tight.weights).abs().max() < 1e-3
    # Transfer is the same linear map on new features.
    other = torch.randn(7, 3, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(result.reward_for(other), other @ result.weights)


def test_maxent_shows_progress_and_passes_each_objective_value(generator, capsys, monkeypatch):
    mdp = random_mdp(12, 3, branch_factor=2, discount=0.9, generator=generator)
    features = torch.randn(12, 2, generator=generator, dtype=torch.float64)
    expert = soft_value_iteration(mdp, features @ torch.tensor([1.0, -1.0], dtype=torch.float64)).policy
    demos = sample_demonstrations(mdp, expert, num_trajectories=20, horizon=5, generator=generator)
    seen = []
    result = maxent_irl(mdp, features, demos, progress=True, callback=lambda i, v: seen.append((i, v)))
    assert "MaxEnt IRL" in capsys.readouterr().err
    # One call per evaluation, in order, with the maximised value; the last is the result's.
    assert [i for i, _ in seen] == list(range(len(result.optimization.values)))
    assert [v for _, v in seen] == [-v for v in result.optimization.values]
    assert seen[-1][1] == -result.optimization.value
    penalty = 0.5 * DEFAULT_L2 * float((result.weights**2).sum())
    assert abs(result.log_likelihood - (seen[-1][1] + penalty)) < 1e-9
    monkeypatch.setenv("REWARDGP_PROGRESS", "0")
    maxent_irl(mdp, features, demos, max_iter=2)
    assert capsys.readouterr().err == ""


def test_the_prior_splits_a_duplicated_feature_evenly_and_the_fit_converges(generator):
    # The likelihood sees only w_0 + w_2 when column 2 copies column 0; the Gaussian prior's
    # optimum divides that sum evenly, where with l2 = 0 any split is optimal.
    mdp = random_mdp(20, 3, branch_factor=2, discount=0.9, generator=generator)
    base = torch.randn(20, 2, generator=generator, dtype=torch.float64)
    features = torch.cat([base, base[:, :1]], dim=1)
    expert = soft_value_iteration(mdp, base @ torch.tensor([1.5, -1.0], dtype=torch.float64)).policy
    demos = sample_demonstrations(mdp, expert, num_trajectories=30, horizon=6, generator=generator)
    init = torch.tensor([2.0, 0.0, -1.0], dtype=torch.float64)
    tight = maxent_irl(mdp, features, demos, init=init, tolerance_change=1e-13, tolerance=1e-12)
    assert abs(float(tight.weights[0] - tight.weights[2])) < 1e-4
    assert abs(float(tight.weights[0])) > 0.1
    # The default stop (1e-8 nats per step) sees the uneven split only through the prior's
    # shallow curvature l2 / 2 along w_0 - w_2, so it stops near, not at, the even one.
    result = maxent_irl(mdp, features, demos, init=init)
    assert result.optimization.converged
    assert abs(float(result.weights[0] - result.weights[2])) < 1e-2


def test_soft_vi_tolerance_keeps_the_objective_error_under_a_tenth_of_the_change_stop(generator):
    mdp = random_mdp(25, 4, branch_factor=3, discount=0.95, generator=generator)
    reward = torch.randn(25, generator=generator, dtype=torch.float64)
    demos = sample_demonstrations(
        mdp, soft_value_iteration(mdp, reward).policy, num_trajectories=10, horizon=7, generator=generator
    )
    change, tolerance = stopping_tolerances(demos, 1e-4)
    steps = demos.num_trajectories * demos.horizon
    assert change == 1e-4 * steps
    counts = demos.state_action_counts(mdp)
    loose = soft_value_iteration(mdp, reward, tolerance=tolerance)
    exact = soft_value_iteration(mdp, reward, tolerance=1e-13)
    assert (loose.values - exact.values).abs().max() <= tolerance
    error = abs(float((counts * (loose.log_policy - exact.log_policy)).sum()))
    assert error <= 2 * tolerance * steps
    assert 2 * tolerance * steps == pytest.approx(change / 10)

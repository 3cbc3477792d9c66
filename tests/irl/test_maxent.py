"""MaxEnt IRL recovers a reward that is linear in the features."""

import torch

from rewardgp.irl.demonstrations import sample_demonstrations
from rewardgp.irl.maxent import maxent_irl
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
    # At the optimum F^T (mu_s - D) = 0.
    policy = soft_value_iteration(mdp, result.reward).policy
    d = state_visitation(mdp, policy, initial=demos.start_weights(mdp))
    gradient = features.T @ (demos.state_action_counts(mdp).sum(-1) - d)
    assert gradient.abs().max() < 1e-4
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
    assert seen[-1][1] == result.log_likelihood  # l2 = 0
    monkeypatch.setenv("REWARDGP_PROGRESS", "0")
    maxent_irl(mdp, features, demos, max_iter=2)
    assert capsys.readouterr().err == ""

"""EVD and demonstrations: definitions checked against direct computations."""

import pytest
import torch

from rewardgp.irl.demonstrations import Demonstration, sample_demonstrations
from rewardgp.irl.mdp import random_mdp
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import soft_value_iteration, state_visitation, value_iteration


@pytest.fixture
def mdp(generator):
    return random_mdp(15, 3, branch_factor=3, discount=0.9, generator=generator)


def test_evd_is_zero_for_the_true_reward_and_positive_otherwise(mdp, generator):
    true = torch.randn(15, generator=generator, dtype=torch.float64)
    assert abs(float(expected_value_difference(mdp, true, true))) < 1e-8
    assert abs(float(expected_value_difference(mdp, true, 3 * true + 1))) < 1e-8  # same optimal policy
    others = torch.randn(20, 15, generator=generator, dtype=torch.float64)
    evd = expected_value_difference(mdp, true, others)
    assert evd.shape == (20,) and (evd > -1e-8).all() and (evd > 1e-3).any()
    assert float(expected_value_difference(mdp, true, -true)) > float(evd.min())


def test_evd_equals_the_toolkits_visitation_form(mdp, generator):
    # valuescore.m: D_pi^T r with D from uniform start weights 1/S.
    true = torch.randn(15, generator=generator, dtype=torch.float64)
    learned = torch.randn(15, generator=generator, dtype=torch.float64)
    uniform = torch.full((15,), 1 / 15, dtype=torch.float64)
    d_best = state_visitation(mdp, value_iteration(mdp, true).policy, initial=uniform, tolerance=1e-12)
    d_learned = state_visitation(mdp, value_iteration(mdp, learned).policy, initial=uniform, tolerance=1e-12)
    expected = d_best @ true - d_learned @ true
    torch.testing.assert_close(expected_value_difference(mdp, true, learned), expected, atol=1e-7, rtol=0)
    soft = expected_value_difference(mdp, true, learned, soft=True)
    assert torch.isfinite(soft)


def test_demonstration_statistics(mdp):
    demos = Demonstration(states=torch.tensor([[0, 1], [1, 1]]), actions=torch.tensor([[2, 0], [0, 0]]))
    counts = demos.state_action_counts(mdp)
    assert counts.sum() == 4 and counts[1, 0] == 3 and counts[0, 2] == 1
    expected = counts.sum(-1) - mdp.discount * torch.einsum("sa,sat->t", counts, mdp.dense())
    torch.testing.assert_close(demos.start_weights(mdp), expected)
    with pytest.raises(ValueError, match="same shape"):
        Demonstration(states=torch.zeros(2, 3, dtype=torch.long), actions=torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="integer"):
        Demonstration(states=torch.zeros(2, 3), actions=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="actions must be < 3"):
        Demonstration(states=torch.zeros(1, 1, dtype=torch.long), actions=torch.full((1, 1), 5)).check(mdp)


def test_sampled_demonstrations_follow_policy_and_dynamics(mdp, generator):
    policy = soft_value_iteration(mdp, torch.randn(15, generator=generator, dtype=torch.float64)).policy
    demos = sample_demonstrations(mdp, policy, num_trajectories=3000, horizon=3, generator=generator)
    assert demos.states.shape == (3000, 3)
    counts = demos.state_action_counts(mdp)
    empirical = counts / counts.sum(-1, keepdim=True).clamp_min(1)
    visited = counts.sum(-1) > 300
    assert (empirical[visited] - policy[visited]).abs().max() < 0.1
    # Every step is a possible transition.
    dense = mdp.dense()
    s, a, nxt = demos.states[:, :-1], demos.actions[:, :-1], demos.states[:, 1:]
    assert (dense[s, a, nxt] > 0).all()
    again = sample_demonstrations(
        mdp, policy, num_trajectories=5, horizon=3, generator=torch.Generator().manual_seed(7)
    )
    same = sample_demonstrations(mdp, policy, num_trajectories=5, horizon=3, generator=torch.Generator().manual_seed(7))
    assert torch.equal(again.states, same.states) and torch.equal(again.actions, same.actions)

"""Tabular IRL inputs at the boundary: tolerances that scale with the dtype, explicit
renormalisation, non-finite rewards with grad, and integer-like arguments (issue 13, item 6)."""

import numpy as np
import pytest
import torch

from rewardgp.irl.demonstrations import Demonstration, sample_demonstrations
from rewardgp.irl.mdp import TabularMDP, random_mdp, renormalize_rows
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import (
    check_policy,
    policy_evaluation,
    policy_evaluation_finite,
    soft_value_iteration,
    soft_value_iteration_finite,
    state_visitation,
    state_visitation_finite,
    value_iteration,
)


@pytest.fixture
def mdp(generator):
    return random_mdp(12, 3, branch_factor=3, discount=0.9, generator=generator)


@pytest.fixture
def policy(mdp, generator):
    return soft_value_iteration(mdp, torch.randn(12, generator=generator, dtype=torch.float64)).policy


def _float32_stochastic(generator, states=20, actions=3):
    """A random row-stochastic matrix normalised in float32, as seals stores its transitions."""
    p = torch.rand(states, actions, states, generator=generator)
    p = p * (torch.rand(p.shape, generator=generator) < 0.3)
    p[..., 0] += 1e-3
    return p / p.sum(-1, keepdim=True)


# --- tolerances that scale with the dtype ---------------------------------------------------


def test_float32_mdp_accepts_its_own_solutions_policies(generator):
    # gamma = 0.99 and rewards of a few units give |V| in the hundreds: exp(Q - logsumexp Q)
    # then sums to 1 +- eps |V| = 1e-5 in float32, which a fixed 1e-6 tolerance refused.
    mdp = random_mdp(30, 4, branch_factor=4, discount=0.99, generator=generator, dtype=torch.float32)
    reward = 3 * torch.randn(30, generator=generator)
    solution = soft_value_iteration(mdp, reward, tolerance=1e-3)
    assert float(solution.values.abs().max()) > 100
    visits = state_visitation(mdp, solution.policy, tolerance=1e-5)
    torch.testing.assert_close(visits.sum(), torch.tensor(100.0), rtol=1e-3, atol=0)
    eps = torch.finfo(torch.float32).eps
    assert float((solution.policy.sum(-1) - 1).abs().max()) <= 8 * eps  # normalised whatever |V|
    # The soft values are the policy's values under the reward plus its entropy bonus.
    entropy_reward = reward[:, None] - solution.log_policy
    values = policy_evaluation(mdp, entropy_reward, solution.policy, tolerance=1e-3)
    torch.testing.assert_close(values, solution.values, rtol=1e-4, atol=1e-2)
    finite = soft_value_iteration_finite(mdp, reward, horizon=200)
    assert float(finite.values.abs().max()) > 100
    assert float((finite.policy.sum(-1) - 1).abs().max()) <= 8 * eps
    steps = state_visitation_finite(mdp, finite.policy, horizon=200)
    torch.testing.assert_close(steps.sum(-1), torch.ones(200), rtol=1e-4, atol=0)
    demos = sample_demonstrations(mdp, solution.policy, num_trajectories=3, horizon=2, generator=generator)
    assert demos.states.shape == (3, 2)


def test_policy_tolerance_scales_with_the_dtype(mdp):
    # sqrt(eps): 3.5e-4 in float32, 1.5e-8 in float64. A row off by 1e-5 is rounding in
    # float32 and an error in float64.
    for dtype, accepted in ((torch.float32, True), (torch.float64, False)):
        m = mdp.to(dtype=dtype)
        policy = torch.full((12, 3), 1 / 3, dtype=dtype)
        policy[4] *= 1 + 1e-5
        if accepted:
            assert check_policy(m, policy) is policy
        else:
            with pytest.raises(ValueError, match=r"rows must sum to 1 \(within 1.5e-08 for torch.float64\).*\(4,\)"):
                check_policy(m, policy)


def test_float32_matrix_cast_to_float64_needs_explicit_renormalisation(generator):
    p32 = _float32_stochastic(generator)
    p64 = p32.double()
    off = (p64.sum(-1) - 1).abs()
    assert float(off.max()) > 1e-13  # float32 rounding: far outside float64's tolerance
    with pytest.raises(ValueError, match=r"sums to 1\.0000000.*renormalize=True"):
        TabularMDP.from_dense(p64, discount=0.9)
    mdp = TabularMDP.from_dense(p64, discount=0.9, renormalize=True)
    torch.testing.assert_close(mdp.dense(), p64, atol=1e-7, rtol=0)
    assert float((mdp.dense().sum(-1) - 1).abs().max()) <= 1e-14
    # The same step for the sparse layout (S x A x K rows, as seals' transitions come).
    sparse = random_mdp(30, 3, generator=generator, dtype=torch.float32)
    rows = sparse.probabilities.double()
    assert float((rows.sum(-1) - 1).abs().max()) > 1e-13
    cast = TabularMDP(sparse.successors, renormalize_rows(rows), 0.9)
    torch.testing.assert_close(cast.probabilities, rows, atol=1e-7, rtol=0)
    # And MDP.to, which casts rows that passed the float32 check.
    up = sparse.to(dtype=torch.float64)
    torch.testing.assert_close(up.probabilities, cast.probabilities)
    assert up.dtype == torch.float64 and float((up.initial.sum() - 1).abs()) <= 1e-14


def test_renormalisation_refuses_rows_that_are_really_wrong(generator):
    p = _float32_stochastic(generator).double()
    p[2, 1] *= 0.9
    with pytest.raises(ValueError, match=r"only rows off 1 by rounding.*the row at \(2, 1\) sums to 0\.9"):
        TabularMDP.from_dense(p, discount=0.9, renormalize=True)
    with pytest.raises(ValueError, match=r"\(2, 1\) sums to 0\.9"):
        renormalize_rows(p)


def test_from_dense_refuses_negative_entries():
    # The positive entries of the first row sum to 1: topk used to drop the -0.3 silently.
    p = torch.tensor([[[0.5, 0.5, -0.3]], [[0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0]]], dtype=torch.float64)
    for renormalize in (False, True):
        with pytest.raises(
            ValueError, match=r"transitions must be non-negative; got -0.3 for \(state 0, action 0, next state 2\)"
        ):
            TabularMDP.from_dense(p, discount=0.9, renormalize=renormalize)


# --- non-finite values ----------------------------------------------------------------------


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
@pytest.mark.parametrize(
    "solve",
    [
        lambda mdp, r, pi: soft_value_iteration(mdp, r),
        lambda mdp, r, pi: soft_value_iteration(mdp, r, implicit=False),
        lambda mdp, r, pi: soft_value_iteration_finite(mdp, r, horizon=3),
        lambda mdp, r, pi: policy_evaluation(mdp, r, pi),
        lambda mdp, r, pi: policy_evaluation_finite(mdp, r, pi, horizon=3),
    ],
)
def test_non_finite_reward_requiring_grad_is_refused(mdp, policy, generator, solve, bad):
    reward = torch.randn(12, generator=generator, dtype=torch.float64)
    reward[3] = bad
    reward.requires_grad_(True)
    with pytest.raises(ValueError, match=f"reward must be finite; got {bad} at index 3"):
        solve(mdp, reward, policy)


def test_non_finite_starts_and_bad_solver_limits_are_refused(mdp, policy):
    nan = torch.full((12,), float("nan"), dtype=torch.float64)
    reward = torch.zeros(12, dtype=torch.float64)
    with pytest.raises(ValueError, match="initial must be finite; got nan at index 0"):
        state_visitation(mdp, policy, initial=nan)
    with pytest.raises(ValueError, match="initial must be finite"):
        state_visitation_finite(mdp, policy, horizon=2, initial=nan)
    with pytest.raises(ValueError, match="initial_values must be finite"):
        soft_value_iteration(mdp, reward, initial_values=nan)
    with pytest.raises(ValueError, match="initial must be finite"):
        sample_demonstrations(mdp, policy, num_trajectories=2, horizon=2, initial=nan)
    for tolerance in (float("nan"), 0.0, -1e-8, "1e-8"):
        with pytest.raises(ValueError, match="tolerance must"):
            soft_value_iteration(mdp, reward, tolerance=tolerance)
    for max_iterations in (0, True, 10.0):
        with pytest.raises(ValueError, match="max_iterations must be a positive integer"):
            state_visitation(mdp, policy, max_iterations=max_iterations)


# --- integer-like arguments -----------------------------------------------------------------


@pytest.mark.parametrize(
    "call",
    [
        lambda mdp, pi, h: soft_value_iteration_finite(mdp, torch.zeros(12, dtype=torch.float64), horizon=h),
        lambda mdp, pi, h: policy_evaluation_finite(mdp, torch.zeros(12, dtype=torch.float64), pi, horizon=h),
        lambda mdp, pi, h: state_visitation_finite(mdp, pi, horizon=h),
        lambda mdp, pi, h: sample_demonstrations(mdp, pi, num_trajectories=2, horizon=h),
    ],
)
def test_horizon_true_is_refused_with_a_message(mdp, policy, call):
    with pytest.raises(ValueError, match=r"horizon must be a positive integer; got True \(bool\)"):
        call(mdp, policy, True)
    with pytest.raises(ValueError, match=r"horizon must be a positive integer; got 2.0 \(float\)"):
        call(mdp, policy, 2.0)


def test_numpy_integer_horizons_and_counts_are_accepted(mdp, policy, generator):
    reward = torch.randn(12, generator=generator, dtype=torch.float64)
    for horizon in (np.int64(4), np.int32(4)):
        solution = soft_value_iteration_finite(mdp, reward, horizon=horizon)
        expected = soft_value_iteration_finite(mdp, reward, horizon=4)
        torch.testing.assert_close(solution.values, expected.values, rtol=0, atol=0)
        torch.testing.assert_close(
            state_visitation_finite(mdp, solution, horizon=horizon), state_visitation_finite(mdp, expected, horizon=4)
        )
        torch.testing.assert_close(
            policy_evaluation_finite(mdp, reward, policy, horizon=horizon),
            policy_evaluation_finite(mdp, reward, policy, horizon=4),
        )
    numpy = sample_demonstrations(
        mdp, policy, num_trajectories=np.int64(5), horizon=np.int32(3), generator=torch.Generator().manual_seed(3)
    )
    plain = sample_demonstrations(
        mdp, policy, num_trajectories=5, horizon=3, generator=torch.Generator().manual_seed(3)
    )
    assert torch.equal(numpy.states, plain.states) and torch.equal(numpy.actions, plain.actions)
    with pytest.raises(ValueError, match=r"num_trajectories must be a positive integer; got True \(bool\)"):
        sample_demonstrations(mdp, policy, num_trajectories=True, horizon=2)
    small = random_mdp(np.int64(6), np.int32(2), branch_factor=np.int64(2), generator=torch.Generator().manual_seed(1))
    again = random_mdp(6, 2, branch_factor=2, generator=torch.Generator().manual_seed(1))
    assert torch.equal(small.successors, again.successors) and torch.equal(small.probabilities, again.probabilities)
    for bad in (True, 2.5):
        with pytest.raises(ValueError, match="branch_factor must be a positive integer"):
            random_mdp(6, 2, branch_factor=bad)


@pytest.mark.parametrize(
    "convert",
    [
        lambda x: x.numpy(),
        lambda x: x.numpy().astype(np.int32),
        lambda x: x.tolist(),
        lambda x: x.int(),
    ],
)
def test_demonstrations_from_arrays_and_lists_equal_the_torch_ones(mdp, convert):
    states, actions = torch.tensor([[0, 1, 5], [11, 2, 2]]), torch.tensor([[2, 0, 1], [0, 0, 2]])
    reference = Demonstration(states=states, actions=actions)
    demos = Demonstration(states=convert(states), actions=convert(actions))
    assert demos.states.dtype == torch.int64 and demos.actions.dtype == torch.int64
    assert torch.equal(demos.states, reference.states) and torch.equal(demos.actions, reference.actions)
    torch.testing.assert_close(demos.state_action_counts(mdp), reference.state_action_counts(mdp))


@pytest.mark.parametrize(
    ("states", "got"),
    [
        (np.array([[0.0, 1.0]]), "float64"),
        (torch.tensor([[0.0, 1.0]]), "float32"),
        ([[0.5, 1.0]], "float32"),
        (np.array([[True, False]]), "bool"),
        ("01", "str"),
    ],
)
def test_non_integer_demonstrations_are_refused_naming_the_expected_type(states, got):
    with pytest.raises(
        ValueError, match=rf"states must hold integers \(an integer tensor, array or list\); got {got}$"
    ):
        Demonstration(states=states, actions=[[0, 0]])


def test_numpy_mdp_inputs_are_accepted_and_bool_discount_refused(mdp, generator):
    from_numpy = TabularMDP(mdp.successors.numpy(), mdp.probabilities.numpy(), np.float64(0.9))
    assert torch.equal(from_numpy.successors, mdp.successors) and from_numpy.discount == 0.9
    with pytest.raises(ValueError, match=r"successors must hold integers .*; got float64"):
        TabularMDP(mdp.successors.double().numpy(), mdp.probabilities, 0.9)
    for discount in (True, "0.9", float("nan")):
        with pytest.raises(ValueError, match="discount must be"):
            TabularMDP(mdp.successors, mdp.probabilities, discount)
    true = torch.randn(12, generator=generator, dtype=torch.float64)
    learned = torch.randn(12, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(value_iteration(mdp, true.numpy()).values, value_iteration(mdp, true).values)
    torch.testing.assert_close(
        expected_value_difference(mdp, true.numpy(), learned.numpy()), expected_value_difference(mdp, true, learned)
    )
    with pytest.raises(ValueError, match="learned_reward must have shape"):
        expected_value_difference(mdp, true, learned[:5])


def test_sample_next_takes_arrays_and_refuses_bad_indices(mdp):
    states, actions = np.array([0, 3, 11]), np.array([2, 0, 1], dtype=np.int32)
    drawn = mdp.sample_next(states, actions, generator=torch.Generator().manual_seed(2))
    again = mdp.sample_next(
        torch.tensor([0, 3, 11]), torch.tensor([2, 0, 1]), generator=torch.Generator().manual_seed(2)
    )
    assert torch.equal(drawn, again)
    assert (mdp.dense()[torch.from_numpy(states), torch.from_numpy(actions).long(), drawn] > 0).all()
    with pytest.raises(ValueError, match=r"states must hold integers .*; got float64"):
        mdp.sample_next(np.array([0.0]), [0])
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 3\); got 3"):
        mdp.sample_next([0], [3])
    with pytest.raises(ValueError, match=r"states must lie in \[0, 12\); got -1"):
        mdp.sample_next([-1], [0])
    with pytest.raises(ValueError, match="same shape"):
        mdp.sample_next([0, 1], [0])

"""Finite-horizon maximum causal entropy IRL (mce_irl): closed forms on a 2-state MDP, the dual's
gradient, occupancy matching at the optimum, ragged demonstrations, errors at the boundary, and,
where ``make install`` has put imitation in its own folder, imitation's ``MCEIRL`` on one problem."""

import math

import numpy as np
import pytest
import torch
from _imitation_peer import PeerMissing, run_peer

from rewardgp.irl.demonstrations import Demonstration
from rewardgp.irl.imitation_compat import imitation_visitation
from rewardgp.irl.maxent import CausalEntropyDual, demonstrated_visitation, discounted_occupancy, mce_irl
from rewardgp.irl.mdp import TabularMDP, random_mdp
from rewardgp.irl.soft_vi import soft_value_iteration_finite, state_visitation_finite


def two_state_mdp(discount):
    """Action ``a`` moves to state ``a`` from either state; start in each state with probability 1/2."""
    p = torch.zeros(2, 2, 2, dtype=torch.float64)
    p[:, 0, 0] = p[:, 1, 1] = 1.0
    return TabularMDP.from_dense(p, discount=discount, initial=torch.tensor([0.5, 0.5], dtype=torch.float64))


def sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x))


def sample_finite(mdp, policy, num, generator):
    """Roll out a time-varying ``T x S x A`` policy: ``N x T`` states and actions, and the ``N`` final states."""
    p = mdp.dense()
    s = torch.multinomial(mdp.initial, num, replacement=True, generator=generator)
    states, actions = [], []
    for step in policy:
        a = torch.multinomial(step[s], 1, generator=generator).squeeze(-1)
        states.append(s)
        actions.append(a)
        s = torch.multinomial(p[s, a], 1, generator=generator).squeeze(-1)
    return torch.stack(states, 1), torch.stack(actions, 1), s


# --- closed forms on the 2-state MDP ---------------------------------------------------------------


@pytest.mark.parametrize("discount", [1.0, 0.7])
def test_two_state_values_policy_and_visitation_in_closed_form(discount):
    """With r = (0, w): V_t(s) = r(s) + c_t, c_{T-1} = log 2, c_t = gamma c_{t+1} + log(1 + e^{gamma w});
    pi_t(1 | s) = sigmoid(gamma w) for t < T-1 and 1/2 at T-1, so D_t(1) = sigmoid(gamma w) for
    1 <= t <= T-1, and imitation's extra row D_T(1) = 1/2 whatever the reward."""
    mdp, horizon, w = two_state_mdp(discount), 5, 1.3
    reward = torch.tensor([0.0, w], dtype=torch.float64)
    solution = soft_value_iteration_finite(mdp, reward, horizon=horizon)
    c = [0.0] * horizon
    c[-1] = math.log(2)
    for t in reversed(range(horizon - 1)):
        c[t] = discount * c[t + 1] + math.log(1 + math.exp(discount * w))
    expected = torch.tensor(c, dtype=torch.float64)[:, None] + reward
    torch.testing.assert_close(solution.values, expected, rtol=1e-14, atol=1e-14)
    q = sigmoid(discount * w)
    move = torch.tensor([[1 - q, q]] * (horizon - 1) + [[0.5, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(solution.policy, move[:, None, :].expand(horizon, 2, 2))
    visitation = state_visitation_finite(mdp, solution, horizon=horizon)
    rows = torch.tensor([[0.5, 0.5]] + [[1 - q, q]] * (horizon - 1), dtype=torch.float64)
    torch.testing.assert_close(visitation, rows)
    torch.testing.assert_close(imitation_visitation(mdp, solution, horizon=horizon)[-1], rows.new_tensor([0.5, 0.5]))


@pytest.mark.parametrize("discount", [1.0, 0.7])
def test_two_state_mce_irl_learns_the_logit_of_the_demonstrated_frequency(discount):
    """One feature, the indicator of state 1: D(1) = 1/2 + sigmoid(gamma w) sum_{t=1}^{T-1} gamma^t,
    so matching the demonstrations' mu(1) = 1/2 + sum_t gamma^t p_t gives w = logit(p) / gamma with
    p = sum_t gamma^t p_t / sum_t gamma^t (t >= 1); the dual is then c_0 + w/2 - w mu(1)."""
    mdp, horizon = two_state_mdp(discount), 4
    # Four trajectories starting twice in each state (the MDP's d_0), in state 1 at steps 1..3 with
    # frequencies 3/4, 1/2, 3/4.
    states = torch.tensor([[0, 1, 1, 1], [1, 1, 0, 1], [0, 1, 1, 0], [1, 0, 0, 1]])
    demo = Demonstration(states=states, actions=torch.roll(states, -1, 1))
    weights = [discount**t for t in range(1, horizon)]
    p = sum(g * f for g, f in zip(weights, [0.75, 0.5, 0.75], strict=True)) / sum(weights)
    features = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    result = mce_irl(mdp, features, demo, horizon=horizon, progress=False)
    w = math.log(p / (1 - p)) / discount
    assert result.optimization.converged
    torch.testing.assert_close(result.weights, torch.tensor([w], dtype=torch.float64), rtol=1e-7, atol=1e-9)
    mu1 = 0.5 + p * sum(weights)
    torch.testing.assert_close(result.target, torch.tensor([1 + sum(weights) - mu1, mu1], dtype=torch.float64))
    torch.testing.assert_close(result.occupancy, result.target, rtol=1e-8, atol=1e-9)
    c0 = discount ** (horizon - 1) * math.log(2) + sum(
        discount**k * math.log(1 + math.exp(discount * w)) for k in range(horizon - 1)
    )
    assert result.dual == pytest.approx(c0 + 0.5 * w - w * mu1, rel=1e-10)
    # Actions play no part in a state reward's occupancy: other actions, the same fit.
    other = mce_irl(mdp, features, Demonstration(states, torch.zeros_like(states)), horizon=horizon, progress=False)
    torch.testing.assert_close(other.weights, result.weights)


# --- the dual and its gradient --------------------------------------------------------------------


def test_dual_gradcheck_and_its_gradient_is_the_occupancy_minus_the_target(generator):
    horizon = 5
    mdp = random_mdp(8, 3, branch_factor=3, discount=0.9, generator=generator)
    target = discounted_occupancy(
        state_visitation_finite(
            mdp, torch.softmax(torch.randn(8, 3, generator=generator, dtype=torch.float64), -1), horizon=horizon
        ),
        0.9,
    )
    dual = CausalEntropyDual(mdp, target, horizon=horizon)
    reward = torch.randn(8, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(dual, (reward,))
    (grad,) = torch.autograd.grad(dual(reward), reward)
    # The occupancy by the forward pass, a route the dual's backward does not take.
    solution = soft_value_iteration_finite(mdp, reward.detach(), horizon=horizon)
    occupancy = discounted_occupancy(state_visitation_finite(mdp, solution.policy, horizon=horizon), 0.9)
    torch.testing.assert_close(grad, occupancy - target, rtol=1e-12, atol=1e-13)
    # Convex: along any segment it lies below its chords.
    a, b = (torch.randn(8, generator=generator, dtype=torch.float64) for _ in range(2))
    for lam in (0.25, 0.5, 0.75):
        assert dual(lam * a + (1 - lam) * b) <= lam * dual(a) + (1 - lam) * dual(b) + 1e-12


# --- occupancy matching at the optimum ---------------------------------------------------------------


@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_mce_irl_matches_a_realisable_occupancy_and_recovers_its_reward(generator, discount):
    horizon = 10
    mdp = random_mdp(30, 4, branch_factor=4, discount=discount, generator=generator)
    features = torch.randn(30, 4, generator=generator, dtype=torch.float64)
    true = torch.randn(4, generator=generator, dtype=torch.float64)
    rows = state_visitation_finite(
        mdp, soft_value_iteration_finite(mdp, features @ true, horizon=horizon), horizon=horizon
    )
    result = mce_irl(mdp, features, rows, horizon=horizon, progress=False)
    torch.testing.assert_close(result.weights, true, rtol=0, atol=1e-6)
    # Where the dual's rounding (eps |V_0|) lets L-BFGS stop: measured 2e-8 at discount 1.
    torch.testing.assert_close(result.visitation, rows, rtol=0, atol=1e-7)
    torch.testing.assert_close(result.occupancy, discounted_occupancy(rows, discount), rtol=0, atol=1e-7)
    assert result.policy.shape == (horizon, 30, 4)
    torch.testing.assert_close(result.reward_for(features[:3]), result.reward[:3])
    # The discounted S vector is the same target.
    again = mce_irl(mdp, features, discounted_occupancy(rows, discount), horizon=horizon, progress=False)
    torch.testing.assert_close(again.weights, result.weights)


def test_mce_irl_matches_the_demonstrated_feature_expectations(generator):
    horizon, discount = 8, 0.95
    mdp = random_mdp(25, 4, branch_factor=4, discount=discount, generator=generator)
    features = torch.rand(25, 3, generator=generator, dtype=torch.float64)
    expert = soft_value_iteration_finite(
        mdp, 3 * features @ torch.tensor([1.0, -1.0, 0.5], dtype=torch.float64), horizon=horizon
    )
    states, actions, _ = sample_finite(mdp, expert.policy, 400, generator)
    demo = Demonstration(states, actions)
    result = mce_irl(mdp, features, demo, horizon=horizon, progress=False)
    mu = discounted_occupancy(demonstrated_visitation(mdp, demo, horizon=horizon), discount)
    torch.testing.assert_close(result.target, mu)
    gap = features.T @ (result.occupancy - mu)
    assert float(gap.abs().max()) < 1e-7
    # A reward that was not fitted (zero) is far from matching them.
    uniform = discounted_occupancy(
        state_visitation_finite(mdp, torch.full((25, 4), 0.25, dtype=torch.float64), horizon=horizon), discount
    )
    assert float((features.T @ (uniform - mu)).abs().max()) > 1e-2


def test_l2_stationarity_and_each_evaluation_reported(generator):
    horizon = 6
    mdp = random_mdp(12, 3, branch_factor=3, discount=1.0, generator=generator)
    features = torch.randn(12, 5, generator=generator, dtype=torch.float64)
    states, actions, _ = sample_finite(mdp, torch.full((horizon, 12, 3), 1 / 3, dtype=torch.float64), 50, generator)
    seen = []
    result = mce_irl(
        mdp,
        features,
        Demonstration(states, actions),
        horizon=horizon,
        l2=0.1,
        progress=False,
        callback=lambda i, v: seen.append((i, v)),
    )
    stationarity = features.T @ (result.occupancy - result.target) + 0.1 * result.weights
    assert float(stationarity.abs().max()) < 1e-8
    assert [i for i, _ in seen] == list(range(result.optimization.evaluations))
    assert seen[-1][1] == pytest.approx(-result.optimization.value)
    assert result.dual == pytest.approx(result.optimization.value - 0.05 * float(result.weights @ result.weights))


# --- ragged demonstrations -------------------------------------------------------------------------


def test_ragged_demonstrations_estimate_each_step_from_the_trajectories_that_reach_it(generator):
    mdp = random_mdp(4, 2, branch_factor=2, discount=0.9, generator=generator)
    trajectories = [
        ([0, 1, 2, 3], [0, 0, 0]),
        ([1, 1], [1]),
        ([2, 3, 3, 0], [1, 0, 1]),
        ([3, 0, 1], [0, 0]),
    ]
    groups = Demonstration.from_ragged_trajectories(
        [type("T", (), {"obs": np.array(o), "acts": np.array(a)})() for o, a in trajectories]
    )
    assert [g.horizon for g in groups] == [3, 2, 1]
    rows = demonstrated_visitation(mdp, groups, horizon=3)
    by_hand = torch.zeros(3, 4, dtype=torch.float64)
    by_hand[0, [0, 1, 2, 3]] = 0.25  # four trajectories reach step 0
    by_hand[1, [1, 3, 0]] = 1 / 3  # three reach step 1
    by_hand[2, [2, 3]] = 0.5  # two reach step 2
    torch.testing.assert_close(rows, by_hand)
    features = torch.eye(4, dtype=torch.float64)
    # No policy of this MDP reaches these rows from a uniform start: l2 gives the dual a minimum.
    with pytest.raises(ValueError, match="dual has no minimum"):
        mce_irl(mdp, features, groups, horizon=3, progress=False)
    from_groups = mce_irl(mdp, features, groups, horizon=3, l2=0.1, progress=False)
    from_rows = mce_irl(mdp, features, by_hand, horizon=3, l2=0.1, progress=False)
    torch.testing.assert_close(from_groups.weights, from_rows.weights)


# --- errors at the boundary -------------------------------------------------------------------------


def test_imitations_rows_and_totals_are_refused_with_the_conversion(generator):
    horizon = 5
    mdp = random_mdp(6, 2, branch_factor=2, discount=0.9, generator=generator)
    solution = soft_value_iteration_finite(
        mdp, torch.randn(6, generator=generator, dtype=torch.float64), horizon=horizon
    )
    theirs = imitation_visitation(mdp, solution, horizon=horizon)
    features = torch.eye(6, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"T \+ 1 = 6 rows, imitation's convention.*pass D\[:5\]"):
        mce_irl(mdp, features, theirs, horizon=horizon)
    with pytest.raises(ValueError, match=r"sums as imitation's Dcum.*subtract gamma\^T D_T"):
        mce_irl(mdp, features, discounted_occupancy(theirs, 0.9), horizon=horizon)
    # Its first T rows are ours.
    mce_irl(mdp, features, theirs[:horizon], horizon=horizon, progress=False, max_iter=2)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"occupancy": torch.full((6,), 1.0)}, "occupancy must sum to"),
        ({"occupancy": torch.tensor([-0.1, 1.1, 1.0, 1.0, 1.0, 1.0])}, "occupancy must be non-negative"),
        ({"occupancy": torch.full((6,), 5 / 6, dtype=torch.float32)}, "occupancy must have the dtype of the MDP"),
        ({"occupancy": torch.full((4, 6), 1 / 6)}, r"occupancy must have T = 5 rows"),
        ({"occupancy": torch.full((5,), 1.0)}, "occupancy must have 6 columns"),
        ({"demonstrations": Demonstration([[0] * 7], [[0] * 7])}, r"7 steps, more than the horizon 5.*states\[:, :5\]"),
        ({"demonstrations": Demonstration([[0, 1, 2]], [[0, 0, 0]])}, "none reaches step 3"),
        ({"demonstrations": Demonstration([[9] * 5], [[0] * 5])}, "states must be < 6"),
        ({"demonstrations": [1, 2]}, "demonstrations must be a Demonstration"),
        ({"l2": -1.0}, "l2 must be >= 0"),
        ({"init": torch.zeros(3, dtype=torch.float64)}, "init must have 6 entries"),
        ({"features": torch.eye(5, dtype=torch.float64)}, "features must have one row per state"),
        ({"horizon": 0}, "horizon must be a positive integer"),
    ],
)
def test_bad_input_is_refused_clearly(generator, change, message):
    mdp = random_mdp(6, 2, branch_factor=2, discount=1.0, generator=generator)
    args = {"features": torch.eye(6, dtype=torch.float64), "horizon": 5}
    demonstrations = change.pop("demonstrations", change.pop("occupancy", torch.full((6,), 5 / 6, dtype=torch.float64)))
    if isinstance(demonstrations, torch.Tensor) and demonstrations.dtype == torch.float32 and "dtype" not in message:
        demonstrations = demonstrations.double()
    args.update(change)
    with pytest.raises(ValueError, match=message):
        mce_irl(mdp, args.pop("features"), demonstrations, progress=False, **args)


# --- against imitation's MCEIRL ----------------------------------------------------------------------


def test_mce_irl_agrees_with_imitations_mceirl(generator):
    """One small problem (12 states, 3 actions, horizon 8, 4 random features, discount 1): the
    occupancy of a reward F w*, given to each learner in its own convention (T + 1 rows summed for
    imitation's MCEIRL, T rows for ours). Both recover w*; imitation's final occupancy is ours plus
    D_T. The trajectories' occupancy imitation counts is ours plus gamma^T times the final states'."""
    horizon, discount = 8, 1.0
    mdp = random_mdp(12, 3, branch_factor=3, discount=discount, generator=generator)
    initial = torch.rand(12, generator=generator, dtype=torch.float64)
    mdp = mdp.with_initial(initial / initial.sum())
    features = torch.randn(12, 4, generator=generator, dtype=torch.float64)
    true = torch.randn(4, generator=generator, dtype=torch.float64)
    solution = soft_value_iteration_finite(mdp, features @ true, horizon=horizon)
    theirs = imitation_visitation(mdp, solution, horizon=horizon)
    states, actions, final = sample_finite(mdp, solution.policy, 20, generator)
    obs = torch.cat([states, final[:, None]], 1)
    try:
        peer = run_peer(
            "mceirl",
            {
                "transition_matrix": mdp.dense().numpy(),
                "initial_state_dist": mdp.initial.numpy(),
                "observation_matrix": features.numpy(),
                "horizon": horizon,
                "discount": discount,
                "occupancy": discounted_occupancy(theirs, discount).numpy(),
                "lr": 0.05,
                "max_iter": 20_000,
                "linf_eps": 1e-8,
                "grad_l2_eps": 0.0,
                "lengths": np.full(20, horizon),
                "obs": obs.reshape(-1).numpy(),
                "acts": actions.reshape(-1).numpy(),
                "trajectory_discount": 0.9,
            },
        )
    except PeerMissing as err:
        pytest.skip(f"imitation is not importable, so the comparison with it is skipped: {err}")
    ours = mce_irl(mdp, features, theirs[:horizon], horizon=horizon, progress=False)
    # Measured: ours within 3e-8 of w*, imitation's (338 Adam steps to linf 1e-8) within 6e-9.
    torch.testing.assert_close(ours.weights, true, rtol=0, atol=1e-6)
    np.testing.assert_allclose(peer["weights"], true.numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(peer["weights"], ours.weights.numpy(), rtol=0, atol=1e-6)
    centred = peer["reward"] - peer["reward"].mean()  # imitation's network adds a bias
    np.testing.assert_allclose(centred, (ours.reward - ours.reward.mean()).numpy(), rtol=0, atol=1e-5)
    final_row = imitation_visitation(mdp, ours.policy, horizon=horizon)[-1]
    np.testing.assert_allclose(peer["visitation"], (ours.occupancy + final_row).numpy(), rtol=0, atol=1e-7)
    # Trajectories: imitation counts obs[0..T] with gamma^t; ours counts obs[0..T-1].
    demo = Demonstration.from_arrays(obs, actions)
    ours_counted = discounted_occupancy(demonstrated_visitation(mdp, demo, horizon=horizon), 0.9)
    finals = torch.bincount(final, minlength=12).double() / 20
    np.testing.assert_allclose(peer["trajectory_occupancy"], (ours_counted + 0.9**horizon * finals).numpy(), atol=1e-13)

"""Soft and hard value iteration, policy evaluation and visitation: against a plain loop
implementation written here, a 3-state MDP solved by hand, invariants and finite differences."""

import math

import pytest
import torch

from rewardgp.irl.demonstrations import Demonstration
from rewardgp.irl.mdp import TabularMDP, random_mdp
from rewardgp.irl.soft_vi import (
    FiniteSoftSolution,
    policy_evaluation,
    policy_evaluation_finite,
    soft_value_iteration,
    soft_value_iteration_finite,
    state_visitation,
    state_visitation_finite,
    value_iteration,
)

# --- an independent implementation: Python floats, loops over states, actions, successors ---


def _lists(mdp):
    succ, prob = mdp.successors.tolist(), mdp.probabilities.tolist()
    return [
        [list(zip(succ[s][a], prob[s][a], strict=True)) for a in range(mdp.num_actions)] for s in range(mdp.num_states)
    ]


def plain_soft_vi(mdp, reward, sweeps=3000, hard=False):
    """reward[s][a]; returns V[s], pi[s][a]."""
    table = _lists(mdp)
    g = mdp.discount
    values = [0.0] * mdp.num_states
    for _ in range(sweeps):
        new = []
        for s, pairs in enumerate(table):
            qs = [reward[s][a] + g * sum(p * values[t] for t, p in pairs[a]) for a in range(len(pairs))]
            if hard:
                new.append(max(qs))
            else:
                m = max(qs)
                new.append(m + math.log(sum(math.exp(q - m) for q in qs)))
        values = new
    policy = []
    for s, pairs in enumerate(table):
        qs = [reward[s][a] + g * sum(p * values[t] for t, p in pairs[a]) for a in range(len(pairs))]
        policy.append([math.exp(q - values[s]) for q in qs])
    return values, policy


def plain_visitation(mdp, policy, initial, sweeps=3000):
    table = _lists(mdp)
    d = list(initial)
    for _ in range(sweeps):
        new = list(initial)
        for s, pairs in enumerate(table):
            for a, pa in enumerate(pairs):
                for t, p in pa:
                    new[t] += mdp.discount * d[s] * policy[s][a] * p
        d = new
    return d


def plain_finite(mdp, reward, horizon):
    """The recurrence of imitation's mce_partition_fh, in loops; returns V[t][s], pi[t][s][a]."""
    table = _lists(mdp)
    g = mdp.discount
    nxt = [0.0] * mdp.num_states
    values, policies = [], []
    for _ in range(horizon):
        vs, ps = [], []
        for s, pairs in enumerate(table):
            qs = [reward[s][a] + g * sum(p * nxt[t] for t, p in pairs[a]) for a in range(len(pairs))]
            v = math.log(sum(math.exp(q) for q in qs))
            vs.append(v)
            ps.append([math.exp(q - v) for q in qs])
        values.insert(0, vs)
        policies.insert(0, ps)
        nxt = vs
    return values, policies


def t64(x):
    return torch.tensor(x, dtype=torch.float64)


@pytest.fixture
def mdp(generator):
    return random_mdp(12, 3, branch_factor=3, discount=0.8, generator=generator)


# --- against the plain implementation ---


@pytest.mark.parametrize("state_action", [False, True])
def test_soft_vi_matches_plain_loops(mdp, generator, state_action):
    shape = (12, 3) if state_action else (12,)
    reward = torch.randn(shape, generator=generator, dtype=torch.float64)
    table = reward.tolist() if state_action else [[r] * 3 for r in reward.tolist()]
    values, policy = plain_soft_vi(mdp, table, sweeps=400)
    solution = soft_value_iteration(mdp, reward, tolerance=1e-12)
    assert solution.converged
    torch.testing.assert_close(solution.values, t64(values), atol=1e-10, rtol=0)
    torch.testing.assert_close(solution.policy, t64(policy), atol=1e-10, rtol=0)
    torch.testing.assert_close(solution.policy.sum(-1), torch.ones(12, dtype=torch.float64))


def test_hard_vi_and_policy_evaluation_match_plain_loops(mdp, generator):
    reward = torch.randn(12, 3, generator=generator, dtype=torch.float64)
    values, _ = plain_soft_vi(mdp, reward.tolist(), sweeps=400, hard=True)
    solution = value_iteration(mdp, reward, tolerance=1e-12)
    torch.testing.assert_close(solution.values, t64(values), atol=1e-10, rtol=0)
    torch.testing.assert_close(solution.values, solution.q_values.amax(-1), atol=1e-10, rtol=0)
    assert (solution.q_values.gather(-1, solution.actions[:, None]).squeeze(-1) == solution.q_values.amax(-1)).all()
    # The greedy policy's value is the optimal value; check against a dense linear solve.
    p_pi = torch.einsum("sa,sat->st", solution.policy, mdp.dense())
    r_pi = (solution.policy * reward).sum(-1)
    exact = torch.linalg.solve(torch.eye(12, dtype=torch.float64) - mdp.discount * p_pi, r_pi)
    torch.testing.assert_close(policy_evaluation(mdp, reward, solution.policy, tolerance=1e-12), exact)
    torch.testing.assert_close(exact, solution.values, atol=1e-9, rtol=0)


def test_visitation_matches_plain_loops_and_sums_to_effective_horizon(mdp, generator):
    policy = torch.softmax(torch.randn(12, 3, generator=generator, dtype=torch.float64), -1)
    initial = torch.softmax(torch.randn(12, generator=generator, dtype=torch.float64), -1)
    expected = plain_visitation(mdp, policy.tolist(), initial.tolist(), sweeps=300)
    d = state_visitation(mdp, policy, initial=initial, tolerance=1e-13)
    torch.testing.assert_close(d, t64(expected), atol=1e-10, rtol=0)
    torch.testing.assert_close(d.sum(), t64(1 / (1 - mdp.discount)))
    assert (d >= 0).all()


def test_finite_horizon_matches_plain_loops_and_visits_horizon_states(generator):
    mdp = random_mdp(10, 3, branch_factor=4, discount=1.0, generator=generator)
    reward = torch.randn(10, generator=generator, dtype=torch.float64)
    values, policies = plain_finite(mdp, [[r] * 3 for r in reward.tolist()], horizon=7)
    solution = soft_value_iteration_finite(mdp, reward, horizon=7)
    torch.testing.assert_close(solution.values, t64(values))
    torch.testing.assert_close(solution.policy, t64(policies))
    d = state_visitation_finite(mdp, solution.policy, horizon=7)
    assert d.shape == (7, 10)
    torch.testing.assert_close(d.sum(-1), torch.ones(7, dtype=torch.float64))
    torch.testing.assert_close(d.sum(), t64(7.0))
    # The value at t = 0 is the expected sum of rewards along the visitation.
    v = policy_evaluation_finite(mdp, reward, solution.policy, horizon=7)
    torch.testing.assert_close(v[0] @ mdp.initial, (d * reward).sum())


def test_batched_rewards_solve_independently(mdp, generator):
    rewards = torch.randn(2, 3, 12, generator=generator, dtype=torch.float64)
    batched = soft_value_iteration(mdp, rewards, tolerance=1e-11)
    assert batched.values.shape == (2, 3, 12) and batched.log_policy.shape == (2, 3, 12, 3)
    for i in range(2):
        for j in range(3):
            single = soft_value_iteration(mdp, rewards[i, j], tolerance=1e-11)
            torch.testing.assert_close(batched.values[i, j], single.values, atol=1e-9, rtol=0)
    d = state_visitation(mdp, batched.policy)
    torch.testing.assert_close(d.sum(-1), torch.full((2, 3), 1 / (1 - mdp.discount), dtype=torch.float64))


# --- a 3-state MDP solved by hand ---


def test_three_state_mdp_by_hand():
    # State 0 chooses: action 0 leads to state 1 with probability 0.8 (else 2), action 1
    # to state 2 with 0.8 (else 1). States 1 and 2 absorb; reward 1 in state 1, 0 elsewhere.
    g = 0.9
    p = torch.zeros(3, 2, 3, dtype=torch.float64)
    p[0, 0, 1], p[0, 0, 2] = 0.8, 0.2
    p[0, 1, 1], p[0, 1, 2] = 0.2, 0.8
    p[1, :, 1] = 1.0
    p[2, :, 2] = 1.0
    mdp = TabularMDP.from_dense(p, discount=g, initial=t64([1.0, 0.0, 0.0]))
    reward = t64([0.0, 1.0, 0.0])

    v1 = (1 + math.log(2)) / (1 - g)  # V = log(2 e^{1 + g V})
    v2 = math.log(2) / (1 - g)
    q0 = [g * (0.8 * v1 + 0.2 * v2), g * (0.2 * v1 + 0.8 * v2)]
    v0 = math.log(math.exp(q0[0]) + math.exp(q0[1]))
    pi0 = math.exp(q0[0] - v0)
    soft = soft_value_iteration(mdp, reward, tolerance=1e-12)
    torch.testing.assert_close(soft.values, t64([v0, v1, v2]))
    torch.testing.assert_close(soft.policy[0], t64([pi0, 1 - pi0]))
    torch.testing.assert_close(soft.policy[1:], torch.full((2, 2), 0.5, dtype=torch.float64))

    reach1 = 0.8 * pi0 + 0.2 * (1 - pi0)
    d = state_visitation(mdp, soft.policy, tolerance=1e-13)
    torch.testing.assert_close(d, t64([1.0, g * reach1 / (1 - g), g * (1 - reach1) / (1 - g)]))

    hard = value_iteration(mdp, reward, tolerance=1e-12)
    torch.testing.assert_close(hard.values, t64([g * 0.8 / (1 - g), 1 / (1 - g), 0.0]))
    assert hard.actions[0] == 0

    finite = soft_value_iteration_finite(mdp, reward, horizon=2)
    # V_1 = log sum_a e^{r}: log 2, 1 + log 2, log 2; V_0(1) = log(2 e^{1 + g V_1(1)}).
    torch.testing.assert_close(finite.values[1], t64([math.log(2), 1 + math.log(2), math.log(2)]))
    torch.testing.assert_close(finite.values[0, 1], t64(math.log(2) + 1 + g * (1 + math.log(2))))


# --- gradients ---


def test_soft_vi_gradients_match_finite_differences_and_unrolled_autograd(mdp, generator):
    reward = torch.randn(12, 3, generator=generator, dtype=torch.float64, requires_grad=True)

    def implicit(r):
        solution = soft_value_iteration(mdp, r, tolerance=1e-13)
        return solution.values, solution.log_policy

    assert torch.autograd.gradcheck(implicit, (reward,), atol=1e-6)
    weights = torch.randn(12, 3, generator=generator, dtype=torch.float64)
    v = torch.randn(12, generator=generator, dtype=torch.float64)
    a = soft_value_iteration(mdp, reward, tolerance=1e-13)
    b = soft_value_iteration(mdp, reward, tolerance=1e-13, implicit=False)
    grad_a = torch.autograd.grad((a.log_policy * weights).sum() + (a.values * v).sum(), reward)[0]
    grad_b = torch.autograd.grad((b.log_policy * weights).sum() + (b.values * v).sum(), reward)[0]
    torch.testing.assert_close(grad_a, grad_b, atol=1e-10, rtol=0)


def test_visitation_and_policy_evaluation_gradients(mdp, generator):
    logits = torch.randn(12, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    initial = torch.rand(12, generator=generator, dtype=torch.float64, requires_grad=True)
    reward = torch.randn(12, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda z, d0: state_visitation(mdp, torch.softmax(z, -1), initial=d0, tolerance=1e-13), (logits, initial)
    )
    assert torch.autograd.gradcheck(
        lambda z, r: policy_evaluation(mdp, r, torch.softmax(z, -1), tolerance=1e-13), (logits, reward)
    )


def test_maxent_gradient_is_demonstrated_minus_expected_visitation(generator):
    # d/dw sum mu_sa log pi_w(a|s) = F^T (mu_s - D), D the flow from mu_s - gamma P^T mu_sa.
    mdp = random_mdp(15, 4, branch_factor=3, discount=0.9, generator=generator)
    features = torch.randn(15, 5, generator=generator, dtype=torch.float64)
    w = torch.randn(5, generator=generator, dtype=torch.float64, requires_grad=True)
    demos = Demonstration(
        states=torch.randint(0, 15, (6, 5), generator=generator),
        actions=torch.randint(0, 4, (6, 5), generator=generator),
    )
    counts = demos.state_action_counts(mdp)

    def log_likelihood(weights, implicit=True):
        solution = soft_value_iteration(mdp, features @ weights, tolerance=1e-13, implicit=implicit)
        return (counts * solution.log_policy).sum()

    (autograd,) = torch.autograd.grad(log_likelihood(w), w)
    (unrolled,) = torch.autograd.grad(log_likelihood(w, implicit=False), w)
    policy = soft_value_iteration(mdp, features @ w.detach(), tolerance=1e-13).policy
    d = state_visitation(mdp, policy, initial=demos.start_weights(mdp), tolerance=1e-13)
    closed_form = features.T @ (counts.sum(-1) - d)
    torch.testing.assert_close(autograd, closed_form, atol=1e-9, rtol=0)
    torch.testing.assert_close(unrolled, closed_form, atol=1e-9, rtol=0)
    eps = 1e-6
    for i in range(5):
        step = torch.zeros(5, dtype=torch.float64)
        step[i] = eps
        with torch.no_grad():
            fd = (log_likelihood(w + step) - log_likelihood(w - step)) / (2 * eps)
        assert abs(float(fd) - float(closed_form[i])) < 1e-5


def test_finite_horizon_gradcheck(generator):
    mdp = random_mdp(6, 2, branch_factor=2, discount=0.95, generator=generator)
    reward = torch.randn(6, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda r: state_visitation_finite(mdp, soft_value_iteration_finite(mdp, r, horizon=4).policy, horizon=4),
        (reward,),
    )


def _dense_finite(p, reward, horizon, gamma):
    """The finite recursions with a dense ``S x A x S`` array, unrolled for autograd."""
    value = torch.zeros(reward.shape[:-1], dtype=reward.dtype)
    values, log_policies = [], []
    for _ in range(horizon):
        q = reward + gamma * torch.einsum("sat,...t->...sa", p, value)
        value = torch.logsumexp(q, -1)
        values.insert(0, value)
        log_policies.insert(0, q - value.unsqueeze(-1))
    return torch.stack(values, -2), torch.stack(log_policies, -3)


def test_finite_horizon_adjoints_match_autograd_through_dense_unrolled_recursions(generator):
    mdp = random_mdp(9, 3, branch_factor=3, discount=0.9, generator=generator)
    p = mdp.dense()
    reward = torch.randn(2, 9, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    logits = torch.randn(2, 5, 9, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    initial = torch.rand(9, generator=generator, dtype=torch.float64, requires_grad=True)
    w_v, w_l, w_q, w_d = (
        torch.randn(s, generator=generator, dtype=torch.float64) for s in [(2, 5, 9)] + [(2, 5, 9, 3)] * 2 + [(2, 5, 9)]
    )

    solution = soft_value_iteration_finite(mdp, reward, horizon=5)
    values, log_policy = _dense_finite(p, reward, 5, mdp.discount)
    torch.testing.assert_close(solution.values, values)
    torch.testing.assert_close(solution.log_policy, log_policy)
    ours = (solution.values * w_v).sum() + (solution.log_policy * w_l).sum() + (solution.q_values * w_q).sum()
    dense = (values * w_v).sum() + (log_policy * w_l).sum() + ((log_policy + values.unsqueeze(-1)) * w_q).sum()
    torch.testing.assert_close(torch.autograd.grad(ours, reward)[0], torch.autograd.grad(dense, reward)[0])

    policy = torch.softmax(logits, -1)
    d = state_visitation_finite(mdp, policy, horizon=5, initial=initial)
    rows, x = [initial.expand(2, 9)], initial.expand(2, 9)
    for t in range(4):
        x = torch.einsum("bs,bsa,sat->bt", x, policy[:, t], p)
        rows.append(x)
    plain = torch.stack(rows, -2)
    torch.testing.assert_close(d, plain)
    ours = torch.autograd.grad((d * w_d).sum(), (logits, initial), retain_graph=True)
    dense = torch.autograd.grad((plain * w_d).sum(), (logits, initial))
    for a, b in zip(ours, dense, strict=True):
        torch.testing.assert_close(a, b)
    # A stationary policy is expanded over the horizon; its gradient sums over the steps.
    stationary = torch.softmax(logits[0, 0], -1)
    grad = torch.autograd.grad(state_visitation_finite(mdp, stationary, horizon=5).sum(-1).square().sum(), logits)[0]
    assert torch.isfinite(grad).all()
    assert torch.autograd.gradcheck(
        lambda z: state_visitation_finite(mdp, torch.softmax(z, -1), horizon=4),
        (logits[0, 0].detach().requires_grad_(),),
    )


def test_visitation_from_the_solution_matches_visitation_from_its_probabilities(generator):
    mdp = random_mdp(9, 3, branch_factor=3, discount=1.0, generator=generator)
    reward = torch.randn(2, 9, generator=generator, dtype=torch.float64, requires_grad=True)
    initial = torch.rand(9, generator=generator, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(2, 6, 9, generator=generator, dtype=torch.float64)
    solution = soft_value_iteration_finite(mdp, reward, horizon=6)
    fused = state_visitation_finite(mdp, solution, horizon=6, initial=initial)
    plain = state_visitation_finite(mdp, solution.policy, horizon=6, initial=initial)
    torch.testing.assert_close(fused, plain)
    grads = torch.autograd.grad((fused * weights).sum(), (reward, initial), retain_graph=True)
    for a, b in zip(grads, torch.autograd.grad((plain * weights).sum(), (reward, initial)), strict=True):
        torch.testing.assert_close(a, b)
    assert torch.autograd.gradcheck(
        lambda r: state_visitation_finite(mdp, soft_value_iteration_finite(mdp, r, horizon=4), horizon=4),
        (reward[0].detach().requires_grad_(),),
    )
    with pytest.raises(ValueError, match="log-policy must have shape"):
        state_visitation_finite(mdp, solution, horizon=5)
    single = FiniteSoftSolution(
        values=solution.values[0].detach().float(), log_policy=solution.log_policy[0].detach().float()
    )
    with pytest.raises(ValueError, match="must have the dtype of the MDP"):
        state_visitation_finite(mdp, single, horizon=6)


# --- boundaries ---


def test_infinite_horizon_needs_discount_below_one(generator):
    mdp = random_mdp(5, 2, branch_factor=2, discount=1.0, generator=generator)
    with pytest.raises(ValueError, match="discount < 1"):
        soft_value_iteration(mdp, torch.zeros(5, dtype=torch.float64))


def test_bad_reward_and_policy_are_refused(mdp):
    with pytest.raises(ValueError, match="reward must have shape"):
        soft_value_iteration(mdp, torch.zeros(7, dtype=torch.float64))
    with pytest.raises(ValueError, match="dtype"):
        soft_value_iteration(mdp, torch.zeros(12, dtype=torch.float32))
    with pytest.raises(ValueError, match="rows must sum to 1"):
        state_visitation(mdp, torch.full((12, 3), 0.5, dtype=torch.float64))
    with pytest.raises(ValueError, match="horizon must be a positive integer"):
        soft_value_iteration_finite(mdp, torch.zeros(12, dtype=torch.float64), horizon=0)


def test_float32_solves_follow_the_mdp_dtype(generator):
    mdp = random_mdp(20, 3, generator=generator, dtype=torch.float32)
    solution = soft_value_iteration(mdp, torch.randn(20, generator=generator), tolerance=1e-4)
    assert solution.values.dtype == torch.float32
    torch.testing.assert_close(state_visitation(mdp, solution.policy, tolerance=1e-6).sum(), torch.tensor(10.0))


def test_huge_rewards_converge_to_what_rounding_allows(mdp, generator, recwarn):
    # L-BFGS line searches try huge rewards; the absolute tolerance cannot be certified
    # below a few ulps of |V|, and the solve must stop there rather than spin.
    reward = 1e9 * torch.randn(12, generator=generator, dtype=torch.float64)
    solution = soft_value_iteration(mdp, reward, tolerance=1e-10)
    assert solution.converged and solution.iterations < 2000
    hard = value_iteration(mdp, reward, tolerance=1e-10)
    torch.testing.assert_close(solution.values, hard.values, rtol=1e-9, atol=0)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


# --- the in-place sweeps against the straightforward formulas ---


@pytest.mark.parametrize("scale", [1.0, 70.0])
def test_one_reward_sweeps_match_dense_unrolled_recursions_values_and_gradients(generator, scale):
    # One state reward takes the in-place path, the reward added to the values alone
    # (rewardgp.irl.soft_vi.backup._SoftBackup); at scale 70 the values reach thousands, and the policy must still be normalised
    # to a few ulps. Both scales must give the plain recursion.
    mdp = random_mdp(40, 4, branch_factor=5, discount=0.97, generator=generator)
    p = mdp.dense()
    reward = (scale * torch.randn(40, generator=generator, dtype=torch.float64)).requires_grad_()
    w_v, w_l = (
        torch.randn(20, 40, generator=generator, dtype=torch.float64),
        torch.randn(20, 40, 4, generator=generator),
    )
    w_l, w_d = w_l.double(), torch.randn(20, 40, generator=generator, dtype=torch.float64)
    solution = soft_value_iteration_finite(mdp, reward, horizon=20)
    values, log_policy = _dense_finite(p, reward.unsqueeze(-1).expand(40, 4), 20, mdp.discount)
    torch.testing.assert_close(solution.values, values, rtol=1e-12, atol=1e-12 * scale)
    torch.testing.assert_close(solution.log_policy, log_policy, rtol=1e-10, atol=1e-10 * scale)
    torch.testing.assert_close(solution.policy.sum(-1), torch.ones(20, 40, dtype=torch.float64), rtol=0, atol=1e-13)
    visits = state_visitation_finite(mdp, solution, horizon=20)
    rows, x = [mdp.initial], mdp.initial
    for t in range(19):
        x = torch.einsum("s,sa,sat->t", x, log_policy[t].exp(), p)
        rows.append(x)
    plain = torch.stack(rows)
    torch.testing.assert_close(visits, plain)
    ours = (solution.values * w_v).sum() + (solution.log_policy * w_l).sum() + (visits * w_d).sum()
    dense = (values * w_v).sum() + (log_policy * w_l).sum() + (plain * w_d).sum()
    torch.testing.assert_close(torch.autograd.grad(ours, reward)[0], torch.autograd.grad(dense, reward)[0])


def test_a_state_reward_and_the_same_reward_per_state_action_give_the_same_solutions(generator):
    # A state reward cancels from the policy and is added to the values alone (rewardgp.irl.soft_vi
    # .backup._SoftBackup); given per state-action it goes through Q. Same solutions, float64 and float32.
    for dtype, rtol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        mdp = random_mdp(30, 3, branch_factor=4, discount=0.9, generator=generator, dtype=dtype)
        finite = TabularMDP(mdp.successors, mdp.probabilities, 1.0, mdp.initial)
        for scale in (1.0, 100.0):
            reward = scale * torch.randn(30, generator=generator, dtype=dtype)
            per_pair = reward.unsqueeze(-1).repeat(1, 3)
            tolerance = 1e-12 if dtype == torch.float64 else 1e-3
            for r in (reward, per_pair):
                assert r.dim() == 1 or r.stride(-1) == 1  # the second is not a stride-0 view
            a, b = (soft_value_iteration(mdp, r, tolerance=tolerance * scale) for r in (reward, per_pair))
            torch.testing.assert_close(a.values, b.values, rtol=rtol, atol=rtol * scale)
            torch.testing.assert_close(a.log_policy, b.log_policy, rtol=rtol, atol=rtol * scale)
            c, d = (soft_value_iteration_finite(finite, r, horizon=15) for r in (reward, per_pair))
            torch.testing.assert_close(c.values, d.values, rtol=rtol, atol=rtol * scale)
            torch.testing.assert_close(c.log_policy, d.log_policy, rtol=rtol, atol=rtol * scale)
            eps = torch.finfo(dtype).eps
            assert float((c.policy.sum(-1) - 1).abs().max()) <= 8 * eps  # normalised whatever |V|

import math

import pytest
import torch

from rewardgp.optim import Positive, minimize
from rewardgp.policy.gaussian import LinearGaussianPolicy
from rewardgp.policy.reps import (
    EpisodicREPS,
    dual,
    dual_derivatives,
    mixture_log_importance,
    reps_weights,
    reps_weights_batch,
)

D64 = torch.float64


def batch(g, n=30, k=3):
    phi = torch.cat([torch.ones(n, 1, dtype=D64), torch.rand(n, k - 1, generator=g, dtype=D64)], 1)
    rewards = -5 * torch.rand(n, generator=g, dtype=D64) ** 2 + phi[:, min(1, k - 1)]
    return phi, rewards


@pytest.mark.parametrize("epsilon", [0.1, 0.5, 1.0])
def test_kl_bound_holds_and_is_active(generator, epsilon):
    phi, rewards = batch(generator)
    solved = reps_weights(rewards, phi, epsilon=epsilon)
    p = solved.weights
    assert float(p.sum()) == pytest.approx(1.0, abs=1e-12)
    kl = float((p * torch.log(p * len(p))).sum())  # KL to the uniform sample distribution
    assert kl == pytest.approx(solved.kl, abs=1e-12)
    assert kl <= epsilon + 1e-6
    assert kl == pytest.approx(epsilon, abs=1e-4)  # the constraint is active here


def test_weights_follow_exp_advantage_over_eta(generator):
    phi, rewards = batch(generator)
    solved = reps_weights(10 * rewards + 3, phi, epsilon=0.5)
    advantage = 10 * rewards + 3 - phi @ solved.alpha
    w = torch.exp((advantage - advantage.max()) / solved.eta)
    assert torch.allclose(solved.weights, w / w.sum(), atol=1e-10)
    # Affine invariance: the same weights for the unscaled rewards.
    assert torch.allclose(reps_weights(rewards, phi, epsilon=0.5).weights, solved.weights, atol=1e-8)


def test_dual_gradient_against_finite_differences(generator):
    phi, rewards = batch(generator, n=12)
    log_q = torch.log(torch.rand(12, generator=generator, dtype=D64))
    log_q = log_q - torch.logsumexp(log_q, 0)
    eta = torch.tensor(0.7, dtype=D64, requires_grad=True)
    alpha = torch.randn(3, generator=generator, dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda e, a: dual(e, a, rewards, phi, log_q, 0.3), (eta, alpha))
    # dg/deta = eps - KL(p || q), the identity behind the bound.
    g = dual(eta, alpha, rewards, phi, log_q, 0.3)
    (grad_eta,) = torch.autograd.grad(g, eta)
    log_p = log_q + (rewards - phi @ alpha.detach()) / eta.detach()
    log_p = log_p - torch.logsumexp(log_p, 0)
    kl = (log_p.exp() * (log_p - log_q)).sum()
    assert float(grad_eta) == pytest.approx(0.3 - float(kl), abs=1e-10)


def test_context_marginal_is_matched(generator):
    # The alpha constraint: the weighted mean feature equals the sample mean feature.
    phi, rewards = batch(generator)
    solved = reps_weights(rewards, phi, epsilon=0.5)
    assert torch.allclose(solved.weights @ phi, phi.mean(0), atol=1e-6)


def test_reps_converges_on_a_known_quadratic_reward():
    g = torch.Generator().manual_seed(0)
    p, k = 4, 2
    target = torch.tensor([[1.0, -2.0], [0.5, 1.0], [-1.0, 0.0], [2.0, 0.5]], dtype=D64)
    policy = LinearGaussianPolicy(weights=torch.zeros(p, k, dtype=D64), covariance=4 * torch.eye(p, dtype=D64))
    reps = EpisodicREPS(epsilon=0.5)
    for _ in range(60):
        s = 2 * torch.rand(60, 1, generator=g, dtype=D64) - 1
        phi = torch.cat([torch.ones(60, 1, dtype=D64), s], 1)
        omega = policy.sample(phi, generator=g)
        rewards = -((omega - phi @ target.T) ** 2).sum(-1)
        update = reps.update(policy, phi, omega, rewards)
        assert update.weights.kl <= 0.5 + 1e-6
        policy = update.policy
    assert torch.allclose(policy.weights, target, atol=0.05)
    assert float(torch.linalg.eigvalsh(policy.covariance).max()) < 0.01


def test_entropy_bound_limits_the_entropy_loss(generator):
    phi, _ = batch(generator, n=30)
    policy = LinearGaussianPolicy(weights=torch.zeros(10, 3, dtype=D64), covariance=torch.eye(10, dtype=D64))
    omega = policy.sample(phi, generator=generator)
    rewards = -(omega**2).sum(-1)
    free = EpisodicREPS(epsilon=1.0).update(policy, phi, omega, rewards)
    bounded = EpisodicREPS(epsilon=1.0, entropy_bound=0.5).update(policy, phi, omega, rewards)
    assert float(policy.entropy()) - free.entropy > 0.5  # collapse without the bound
    assert bounded.entropy_scaled
    assert float(policy.entropy()) - bounded.entropy == pytest.approx(0.5, abs=1e-8)
    assert torch.allclose(bounded.policy.weights, free.policy.weights)


def test_reused_samples_from_the_same_policy_weigh_like_fresh_ones(generator):
    phi, rewards = batch(generator, n=20)
    policy = LinearGaussianPolicy(weights=torch.zeros(2, 3, dtype=D64), covariance=torch.eye(2, dtype=D64))
    omega = policy.sample(phi, generator=generator)
    log_w = mixture_log_importance(policy, [policy, policy], [10, 10], phi, omega)
    assert torch.allclose(log_w, torch.zeros(20, dtype=D64), atol=1e-12)
    fresh = reps_weights(rewards, phi, epsilon=0.5)
    reused = reps_weights(rewards, phi, epsilon=0.5, log_importance=log_w)
    assert torch.allclose(fresh.weights, reused.weights, atol=1e-10)


def test_importance_weights_by_hand(generator):
    phi, _ = batch(generator, n=4)
    a = LinearGaussianPolicy(weights=torch.zeros(2, 3, dtype=D64), covariance=torch.eye(2, dtype=D64))
    b = LinearGaussianPolicy(weights=torch.ones(2, 3, dtype=D64), covariance=2 * torch.eye(2, dtype=D64))
    omega = torch.randn(4, 2, generator=generator, dtype=D64)
    got = mixture_log_importance(a, [a, b], [1, 3], phi, omega)
    want = [
        math.log(a.log_prob(phi[i : i + 1], omega[i : i + 1]).exp().item())
        - math.log(
            0.25 * a.log_prob(phi[i : i + 1], omega[i : i + 1]).exp().item()
            + 0.75 * b.log_prob(phi[i : i + 1], omega[i : i + 1]).exp().item()
        )
        for i in range(4)
    ]
    assert got.tolist() == pytest.approx(want, abs=1e-10)


def test_bad_input(generator):
    phi, rewards = batch(generator)
    with pytest.raises(ValueError, match="rewards must be finite"):
        reps_weights(torch.full_like(rewards, math.nan), phi, epsilon=0.5)
    with pytest.raises(ValueError, match="epsilon must be > 0"):
        reps_weights(rewards, phi, epsilon=0.0)
    with pytest.raises(ValueError, match="features must have 30 rows"):
        reps_weights(rewards, phi[:5], epsilon=0.5)
    with pytest.raises(ValueError, match="epsilon must be > 0"):
        EpisodicREPS(epsilon=-1)


def test_batched_duals_equal_one_at_a_time(generator):
    phi, _ = batch(generator, n=15)
    rewards = torch.randn(4, 15, generator=generator, dtype=D64)
    together = reps_weights_batch(rewards, phi, epsilon=0.3)
    for j in range(4):
        alone = reps_weights(rewards[j], phi, epsilon=0.3).weights
        assert torch.allclose(together[j], alone, atol=1e-7)


def test_closed_form_derivatives_equal_autograd(generator):
    phi, rewards = batch(generator, n=12)
    log_q = torch.log(torch.rand(12, generator=generator, dtype=D64))
    log_q = log_q - torch.logsumexp(log_q, 0)
    x = torch.cat([torch.tensor([0.7], dtype=D64), torch.randn(3, generator=generator, dtype=D64)])

    def g(x):
        return dual(x[0], x[1:], rewards, phi, log_q, 0.3)

    value, gradient, hessian = dual_derivatives(x[:1], x[1:].unsqueeze(0), rewards.unsqueeze(0), phi, log_q, 0.3)
    assert float(value[0]) == pytest.approx(float(g(x)), abs=1e-12)
    assert torch.allclose(gradient[0], torch.autograd.functional.jacobian(g, x), atol=1e-10)
    assert torch.allclose(hessian[0], torch.autograd.functional.hessian(g, x), atol=1e-9)
    assert float(torch.linalg.eigvalsh(hessian[0]).min()) > -1e-12  # convex


@pytest.mark.parametrize("k", [1, 3])
def test_newton_solution_equals_the_autograd_lbfgs_one(generator, k):
    # An independent path to the same optimum: the shared L-BFGS on dual() by autograd.
    phi, rewards = batch(generator, n=40, k=k)
    log_q = torch.log(torch.rand(40, generator=generator, dtype=D64))
    log_q = log_q - torch.logsumexp(log_q, 0)
    r = (rewards - rewards.mean()) / rewards.std()
    init = {"eta": torch.ones((), dtype=D64), "alpha": torch.zeros(k, dtype=D64)}
    ref = minimize(
        lambda p: dual(p["eta"], p["alpha"], r, phi, log_q, 0.4), init, constraints={"eta": Positive(lower=1e-8)}
    )
    log_p = log_q + (r - phi @ ref.params["alpha"]) / ref.params["eta"]
    want = torch.softmax(log_p, 0)
    solved = reps_weights(rewards, phi, epsilon=0.4, log_importance=log_q + 1.7)  # unnormalised is fine
    assert torch.allclose(solved.weights, want, atol=1e-7)
    assert solved.eta == pytest.approx(float(ref.params["eta"]) * float(rewards.std()), rel=1e-6)
    assert solved.dual.converged and solved.dual.iterations <= 10


def test_greedy_epsilon_puts_the_weight_on_the_best_sample(generator):
    # Above log n no distribution over the samples is that far from q: the update is greedy.
    n = 20
    rewards = torch.randn(n, generator=generator, dtype=D64)
    solved = reps_weights(rewards, torch.ones(n, 1, dtype=D64), epsilon=math.log(n) + 0.5)
    assert int(solved.weights.argmax()) == int(rewards.argmax())
    assert float(solved.weights.max()) > 1 - 1e-6
    assert solved.kl <= math.log(n) + 1e-9


def test_equal_rewards_keep_the_weights_uniform():
    solved = reps_weights(torch.full((10,), 3.0, dtype=D64), torch.ones(10, 1, dtype=D64), epsilon=0.5)
    assert torch.allclose(solved.weights, torch.full((10,), 0.1, dtype=D64), atol=1e-12)


def test_float32_solves_to_its_precision(generator):
    phi, rewards = batch(generator)
    solved = reps_weights(rewards.float(), phi.float(), epsilon=0.5)
    assert solved.weights.dtype == torch.float32
    assert solved.dual.converged, solved.dual.reason
    assert torch.allclose(solved.weights.double(), reps_weights(rewards, phi, epsilon=0.5).weights, atol=1e-5)


def test_features_up_to_a_constant_and_duplicates_give_the_same_weights(generator):
    phi, rewards = batch(generator, n=30, k=3)
    want = reps_weights(rewards, phi, epsilon=0.5).weights
    without_constant = reps_weights(rewards, phi[:, 1:], epsilon=0.5)
    shifted = torch.cat([2 * phi[:, :1], 5 + 3 * phi[:, 1:]], 1)  # another constant, rescaled features
    duplicated = torch.cat([phi, phi[:, 1:2]], 1)  # a flat direction besides the constant's
    for features in (phi[:, 1:], shifted, duplicated):
        assert torch.allclose(reps_weights(rewards, features, epsilon=0.5).weights, want, atol=1e-7)
    # alpha reproduces the weights on the features it is given (its constant part is arbitrary).
    advantage = rewards - phi[:, 1:] @ without_constant.alpha
    assert torch.allclose(torch.softmax(advantage / without_constant.eta, 0), want, atol=1e-8)


def test_bad_features_are_refused(generator):
    phi, rewards = batch(generator)
    phi[3, 1] = math.inf
    with pytest.raises(ValueError, match="features must be finite"):
        reps_weights(rewards, phi, epsilon=0.5)

import math

import pytest
import torch

from rewardgp.policy.gaussian import LinearGaussianPolicy
from rewardgp.policy.reps import EpisodicREPS, dual, mixture_log_importance, reps_weights, reps_weights_batch

D64 = torch.float64


def batch(g, n=30, k=3):
    phi = torch.cat([torch.ones(n, 1, dtype=D64), torch.rand(n, k - 1, generator=g, dtype=D64)], 1)
    rewards = -5 * torch.rand(n, generator=g, dtype=D64) ** 2 + phi[:, 1]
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

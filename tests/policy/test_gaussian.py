import pytest
import torch
from torch.distributions import MultivariateNormal, kl_divergence

from rewardgp.policy.gaussian import LinearGaussianPolicy, floor_eigenvalues

D64 = torch.float64


def random_policy(g, p=4, k=3):
    A = torch.randn(p, p, generator=g, dtype=D64)
    return LinearGaussianPolicy(
        weights=torch.randn(p, k, generator=g, dtype=D64), covariance=A @ A.T + 0.5 * torch.eye(p, dtype=D64)
    )


def features(g, n=6, k=3):
    return torch.cat([torch.ones(n, 1, dtype=D64), torch.randn(n, k - 1, generator=g, dtype=D64)], 1)


def test_log_prob_entropy_and_kl_match_torch_distributions(generator):
    pol, other = random_policy(generator), random_policy(generator)
    phi = features(generator)
    omega = pol.sample(phi, generator=generator)
    ref = MultivariateNormal(phi @ pol.weights.T, covariance_matrix=pol.covariance)
    assert torch.allclose(pol.log_prob(phi, omega), ref.log_prob(omega), atol=1e-10)
    assert float(pol.entropy()) == pytest.approx(float(ref.entropy()[0]), abs=1e-10)
    ref_other = MultivariateNormal(phi @ other.weights.T, covariance_matrix=other.covariance)
    assert float(pol.kl(other, phi)) == pytest.approx(float(kl_divergence(ref, ref_other).mean()), abs=1e-10)


def test_samples_have_the_policy_moments():
    g = torch.Generator().manual_seed(3)
    pol = random_policy(g)
    phi = features(g, n=1).expand(40000, -1)
    omega = pol.sample(phi, generator=g)
    assert torch.allclose(omega.mean(0), pol.mean(phi[:1])[0], atol=0.05)
    assert torch.allclose(torch.cov(omega.T), pol.covariance, atol=0.1)


def test_weighted_ml_equals_weighted_least_squares(generator):
    pol = random_policy(generator, p=3, k=2)
    n = 40
    phi = features(generator, n=n, k=2)
    omega = torch.randn(n, 3, generator=generator, dtype=D64)
    d = torch.rand(n, generator=generator, dtype=D64)
    new = pol.fit(phi, omega, d, ridge=0.0)
    # Weighted least squares by rescaling rows with sqrt(d), solved by lstsq.
    sw = d.sqrt()[:, None]
    W = torch.linalg.lstsq(sw * phi, sw * omega).solution.T
    assert torch.allclose(new.weights, W, atol=1e-10)
    # The unbiased weighted covariance, written as a loop.
    sigma = torch.zeros(3, 3, dtype=D64)
    for i in range(n):
        r = omega[i] - W @ phi[i]
        sigma += d[i] * torch.outer(r, r)
    z = (d.sum() ** 2 - (d**2).sum()) / d.sum()
    assert torch.allclose(new.covariance, sigma / z, atol=1e-10)
    diag = pol.fit(phi, omega, d, ridge=0.0, covariance="diagonal")
    assert torch.allclose(diag.covariance, torch.diag(torch.diagonal(sigma / z)), atol=1e-10)
    half = pol.fit(phi, omega, d, ridge=0.0, shrinkage=0.5)
    assert torch.allclose(half.covariance, 0.5 * sigma / z + 0.5 * pol.covariance, atol=1e-10)


def test_eigenvalue_floor():
    m = torch.diag(torch.tensor([1.0, 1e-14, -1e-3], dtype=D64))
    floored = floor_eigenvalues(m, 1e-6)
    assert torch.allclose(torch.linalg.eigvalsh(floored), torch.tensor([1e-6, 1e-6, 1.0], dtype=D64))


def test_bad_input(generator):
    pol = random_policy(generator)
    phi = features(generator)
    with pytest.raises(ValueError, match="features must have 3 columns"):
        pol.mean(torch.zeros(2, 5, dtype=D64))
    with pytest.raises(ValueError, match="sample_weights must be non-negative"):
        pol.fit(phi, torch.zeros(6, 4, dtype=D64), -torch.ones(6, dtype=D64))
    with pytest.raises(ValueError, match="sample_weights must be finite"):
        pol.fit(phi, torch.zeros(6, 4, dtype=D64), torch.full((6,), float("nan"), dtype=D64))
    with pytest.raises(ValueError, match="parameters must be 6 x 4"):
        pol.fit(phi, torch.zeros(6, 3, dtype=D64), torch.ones(6, dtype=D64))
    with pytest.raises(ValueError, match="covariance must be 4 x 4"):
        LinearGaussianPolicy(weights=torch.zeros(4, 3, dtype=D64), covariance=torch.eye(3, dtype=D64))


def test_eigenvalue_floor_caps_the_condition_number():
    m = torch.diag(torch.tensor([1e8, 1e-10, 1.0], dtype=D64))
    floored = floor_eigenvalues(m, 1e-10, max_condition=1e12)
    assert float(torch.linalg.eigvalsh(floored).min()) == pytest.approx(1e-4)
    torch.linalg.cholesky(floored)  # exists

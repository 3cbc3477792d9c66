"""FeedbackGP: one latent reward seen through ratings, bounded ratings and comparisons (issue 14)."""

import copy
import math

import pytest
import torch
from botorch.acquisition import LogExpectedImprovement, UpperConfidenceBound, qUpperConfidenceBound
from botorch.acquisition.logei import qLogNoisyExpectedImprovement
from botorch.models import PairwiseGP
from botorch.sampling import SobolQMCNormalSampler
from torch.func import functional_call

from rewardgp.models import FeedbackGP, RewardGP
from rewardgp.models.feedback_gp import (
    BoundedRatings,
    Comparisons,
    Ratings,
    _interval_terms,
    log_interval_probability,
)

D64 = torch.float64


def _points(n, d=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, d, generator=g, dtype=D64)
    return x, torch.sin(3 * x).sum(-1), g


def _comparisons(f, m, g, *, noise=1.4142135623730951):
    pairs = torch.randint(0, f.shape[0], (m, 2), generator=g)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    won = f[pairs[:, 0]] - f[pairs[:, 1]] + noise * torch.randn(pairs.shape[0], generator=g, dtype=f.dtype) > 0
    return torch.where(won.unsqueeze(-1), pairs, pairs.flip(-1))


def test_ratings_alone_equal_reward_gp_posterior():
    """Gaussian ratings only: Laplace is exact, so with RewardGP's fitted hyperparameters mapped
    to rating units (outputscale and noise times the standardisation's variance, prior mean
    ``mean + constant * std``, its fitted Normalize) the posteriors agree to 1e-8."""
    x, f, g = _points(10)
    idx = torch.cat([torch.arange(10), torch.tensor([0, 3, 3, 7])])  # repeated ratings of a point
    y = f[idx] + 0.1 * torch.randn(idx.shape[0], generator=g, dtype=D64)
    reference = RewardGP(x[idx], y).fit()
    std = reference.outcome_transform.stdvs.squeeze()
    mean = reference.outcome_transform.means.squeeze()
    kernel = copy.deepcopy(reference.covar_module)
    kernel.outputscale = reference.covar_module.outputscale.detach() * std**2
    model = FeedbackGP(
        x,
        ratings=Ratings(idx, y),
        covar_module=kernel,
        input_transform=copy.deepcopy(reference.input_transform).eval(),
        rating_noise=float(reference.noise_std),
    )
    with torch.no_grad():
        model.prior_mean.fill_(float(mean + reference.mean_module.constant.detach() * std))
    model.update()
    test = torch.rand(7, 2, generator=g, dtype=D64)
    with torch.no_grad():
        want, got = reference.posterior(test), model.posterior(test)
        torch.testing.assert_close(got.mean, want.mean, rtol=0, atol=1e-8)
        torch.testing.assert_close(got.mvn.covariance_matrix, want.mvn.covariance_matrix, rtol=0, atol=1e-8)
        noisy = model.posterior(test, observation_noise=True).variance
        torch.testing.assert_close(noisy, reference.posterior(test, observation_noise=True).variance, rtol=0, atol=1e-8)


def test_gaussian_laplace_evidence_is_the_exact_marginal_likelihood():
    x, f, g = _points(8)
    y = f + 0.2 * torch.randn(8, generator=g, dtype=D64)
    model = FeedbackGP(x, ratings=Ratings(torch.arange(8), y), rating_noise=0.3, priors=False)
    with torch.no_grad():
        xt = model.input_transform.transform(x)
        K = model.covar_module(xt, xt).to_dense() + 0.09 * torch.eye(8, dtype=D64)
        exact = torch.distributions.MultivariateNormal(model.prior_mean.expand(8), K).log_prob(y)
    assert model.log_marginal_likelihood() == pytest.approx(float(exact), abs=1e-9)


@pytest.mark.parametrize("ard", [False, True])
def test_comparisons_alone_equal_pairwise_gp_posterior(ard):
    x, f, g = _points(25, d=3, seed=1)
    pairs = _comparisons(f, 60, g)
    reference = PairwiseGP(x, pairs)
    if not ard:  # a one-lengthscale kernel of the same hyperparameters
        reference = PairwiseGP(
            x, pairs, covar_module=copy.deepcopy(FeedbackGP(x, comparisons=Comparisons(pairs)).covar_module)
        )
    model = FeedbackGP(
        x, comparisons=Comparisons(pairs), covar_module=copy.deepcopy(reference.covar_module), normalize_inputs=False
    )
    z = (model.latent_mode[pairs[:, 0]] - model.latent_mode[pairs[:, 1]]) / math.sqrt(2)
    assert z.abs().max() < 3  # PairwiseProbitLikelihood clamps z to [-3, 3]; here it does not bind
    torch.testing.assert_close(model.latent_mode, reference.utility.detach(), rtol=0, atol=1e-6)
    test = torch.rand(6, 3, generator=g, dtype=D64)
    with torch.no_grad():
        want, got = reference.posterior(test), model.posterior(test)
        torch.testing.assert_close(got.mean, want.mean, rtol=0, atol=1e-6)
        torch.testing.assert_close(got.mvn.covariance_matrix, want.mvn.covariance_matrix, rtol=0, atol=1e-6)


def test_interval_probability_matches_the_normal_cdf_and_stays_finite_in_the_tails():
    z = torch.tensor([0.3, -1.0, 2.0, 0.0], dtype=D64)
    lower = torch.tensor([-0.5, -math.inf, 1.0, 0.2], dtype=D64)
    upper = torch.tensor([0.5, 0.0, math.inf, 0.4], dtype=D64)
    s = torch.tensor(0.7, dtype=D64)
    normal = torch.distributions.Normal(torch.zeros((), dtype=D64), 1.0)
    direct = torch.log(normal.cdf((upper - z) / s) - normal.cdf((lower - z) / s))
    torch.testing.assert_close(log_interval_probability(z, lower, upper, s), direct, rtol=1e-12, atol=0)
    # 60 standard deviations out: the direct difference is 0, log_ndtr is not.
    far = log_interval_probability(
        torch.tensor([60.0, -60.0], dtype=D64),
        torch.tensor([-math.inf, 0.0], dtype=D64),
        torch.tensor([0.0, math.inf], dtype=D64),
        torch.tensor(1.0, dtype=D64),
    )
    torch.testing.assert_close(far, torch.special.log_ndtr(torch.tensor([-60.0, -60.0], dtype=D64)))
    near_one = log_interval_probability(
        torch.tensor([60.0], dtype=D64),
        torch.tensor([0.0], dtype=D64),
        torch.tensor([math.inf], dtype=D64),
        torch.tensor(1.0, dtype=D64),
    )
    assert float(near_one) == 0.0


@pytest.mark.parametrize(
    "lower,upper",
    [(-0.4, 0.1), (-math.inf, 0.2), (0.3, math.inf), (2.0, 2.5)],
    ids=["interval", "at most", "at least", "far right"],
)
def test_censored_likelihood_gradients_pass_gradcheck(lower, upper):
    z = torch.tensor([0.1, -0.7, 1.3], dtype=D64, requires_grad=True)
    scale = torch.tensor(0.4, dtype=D64, requires_grad=True)
    lo = torch.full((3,), lower, dtype=D64, requires_grad=math.isfinite(lower))
    hi = torch.full((3,), upper, dtype=D64, requires_grad=math.isfinite(upper))
    assert torch.autograd.gradcheck(log_interval_probability, (z, lo, hi, scale))
    # The Newton step's own derivatives, and their gradients in z and the noise (the fit's).
    assert torch.autograd.gradcheck(lambda *a: _interval_terms(*a)[1:], (z, lo, hi, scale))
    _, d1, d2 = _interval_terms(z, lo, hi, scale)
    (auto_d1,) = torch.autograd.grad(log_interval_probability(z, lo, hi, scale).sum(), z, create_graph=True)
    (auto_d2,) = torch.autograd.grad(auto_d1.sum(), z)
    torch.testing.assert_close(d1, auto_d1, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(d2, auto_d2, rtol=1e-9, atol=1e-12)
    assert bool((d2 < 0).all())


def _mixed_model(seed=2, **kwargs):
    x, f, g = _points(15, seed=seed)
    ratings = Ratings(torch.arange(5), f[:5] + 0.1 * torch.randn(5, generator=g, dtype=D64))
    clipped = f[5:12].clamp(-0.5, 1.0)
    bounded = BoundedRatings(torch.arange(5, 12), (clipped * 4).round() / 4, low=-0.5, high=1.0, step=0.25)
    pairs = _comparisons(f, 25, g)
    ties = (f[pairs[:, 0]] - f[pairs[:, 1]]).abs() < 0.2
    return FeedbackGP(x, ratings=ratings, bounded=bounded, comparisons=Comparisons(pairs, ties=ties), **kwargs), x, f


def test_laplace_evidence_gradient_matches_finite_differences():
    """The implicit derivative of the mode (one Newton step with the graph) makes the
    evidence's gradient exact: gradcheck over every fitted hyperparameter."""
    model, _, _ = _mixed_model()
    params = dict(model.named_parameters())
    names = sorted(model._learned)
    assert {"log_rating_noise", "log_comparison_noise", "log_tie_band", "prior_mean"} <= set(names)

    def evidence(*values):
        return functional_call(model, dict(zip(names, values, strict=True)), ())

    init = tuple(params[n].detach().clone().requires_grad_(True) for n in names)
    assert torch.autograd.gradcheck(evidence, init, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_fit_raises_the_evidence_and_is_deterministic():
    model, x, f = _mixed_model()
    before = model.log_marginal_likelihood()
    model.fit()
    after = model.log_marginal_likelihood()
    assert after > before
    again, _, _ = _mixed_model()
    assert again.fit().log_marginal_likelihood() == pytest.approx(after, abs=1e-9)  # warm starts round apart
    assert float(model.tie_band) > 0
    with torch.no_grad():
        mean = model.posterior(x).mean.squeeze(-1)
    assert torch.corrcoef(torch.stack([mean, f]))[0, 1] > 0.8


def test_a_clipped_rating_means_at_most_not_exactly():
    x = torch.tensor([[0.0], [1.0]], dtype=D64)
    kwargs = {"normalize_inputs": False, "rating_noise": 0.1}
    exact = FeedbackGP(x, ratings=Ratings(torch.tensor([0, 1]), torch.tensor([0.0, 0.5], dtype=D64)), **kwargs)
    clipped = FeedbackGP(
        x,
        bounded=BoundedRatings(torch.tensor([0, 1]), torch.tensor([0.0, 0.5], dtype=D64), low=0.0, high=1.0),
        **kwargs,
    )
    with torch.no_grad():
        exact.prior_mean.fill_(0.25)
        clipped.prior_mean.fill_(0.25)
    exact.update()
    clipped.update()
    # The interior rating is exact in both; the clipped 0 only says "at most 0".
    assert float(clipped.latent_mode[0]) < float(exact.latent_mode[0]) - 0.05
    assert float(clipped.latent_mode[1]) == pytest.approx(float(exact.latent_mode[1]), abs=0.05)


def test_botorch_acquisition_functions_take_it():
    model, x, _ = _mixed_model()
    candidates = torch.rand(4, 1, 2, dtype=D64, requires_grad=True)
    with torch.no_grad():
        posterior = model.posterior(candidates)
    ucb = UpperConfidenceBound(model, beta=4.0)(candidates)
    torch.testing.assert_close(ucb, posterior.mean.reshape(4) + 2.0 * posterior.variance.sqrt().reshape(4))
    best = float(model.latent_mode.max())
    for acquisition in (
        LogExpectedImprovement(model, best_f=best),
        qUpperConfidenceBound(model, beta=4.0, sampler=SobolQMCNormalSampler(torch.Size([64]), seed=0)),
        qLogNoisyExpectedImprovement(model, X_baseline=x, sampler=SobolQMCNormalSampler(torch.Size([64]), seed=0)),
    ):
        value = acquisition(candidates)
        assert value.shape == (4,) and bool(torch.isfinite(value).all())
        (grad,) = torch.autograd.grad(value.sum(), candidates)
        assert bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0


def test_bad_feedback_is_refused_at_the_boundary():
    x = torch.rand(4, 2, dtype=D64)
    with pytest.raises(ValueError, match="needs some feedback"):
        FeedbackGP(x)
    with pytest.raises(ValueError, match="must index the 4 points"):
        FeedbackGP(x, ratings=Ratings(torch.tensor([0, 4]), torch.zeros(2, dtype=D64)))
    with pytest.raises(ValueError, match="must be finite"):
        FeedbackGP(x, ratings=Ratings(torch.tensor([0, 1]), torch.tensor([0.0, math.nan], dtype=D64)))
    with pytest.raises(ValueError, match=r"must lie in \[0.0, 1.0\]"):
        FeedbackGP(x, bounded=BoundedRatings(torch.tensor([0]), torch.tensor([1.5], dtype=D64), low=0.0, high=1.0))
    with pytest.raises(ValueError, match="compare two points"):
        FeedbackGP(x, comparisons=Comparisons(torch.tensor([[0, 1], [2, 2]])))
    with pytest.raises(ValueError, match="ties must be 2 booleans"):
        FeedbackGP(x, comparisons=Comparisons(torch.tensor([[0, 1], [2, 3]]), ties=torch.tensor([1, 0])))


@pytest.mark.filterwarnings("ignore:A not p.d., added jitter")
def test_posterior_at_many_points_is_lazy_and_samples():
    """At the training points and their neighbours the covariance is PSD only up to rounding:
    the posterior is not factored when built, and BoTorch's sampler adds its jitter."""
    x, f, g = _points(40, d=1, seed=3)
    model = FeedbackGP(x, comparisons=Comparisons(_comparisons(f, 80, g)))
    test = torch.cat([x, x + 1e-9])
    with torch.no_grad():
        posterior = model.posterior(test)
        samples = SobolQMCNormalSampler(torch.Size([8]), seed=0)(posterior)
    assert samples.shape == (8, 80, 1) and bool(torch.isfinite(samples).all())
    assert float(posterior.variance.min()) > -1e-9


def test_censoring_clipped_ratings_beats_taking_them_as_exact():
    """A third of the ratings are clipped at the top of the scale: read as "at least 1.6" the
    reward is recovered with half the error of reading them as exactly 1.6."""
    x, f, g = _points(60)
    pairs = _comparisons(f, 300, g, noise=0.42)
    clipped = (f + 0.1 * torch.randn(60, generator=g, dtype=D64)).clamp(0.3, 1.6)
    assert int((clipped >= 1.6).sum()) >= 15
    censored = FeedbackGP(
        x, bounded=BoundedRatings(torch.arange(60), clipped, low=0.3, high=1.6), comparisons=Comparisons(pairs)
    ).fit()
    naive = FeedbackGP(x, ratings=Ratings(torch.arange(60), clipped), comparisons=Comparisons(pairs)).fit()
    with torch.no_grad():
        errors = [(m.posterior(x).mean.squeeze(-1) - f).pow(2).mean().sqrt() for m in (censored, naive)]
    assert errors[0] < 0.1 and errors[0] < 0.7 * errors[1], errors


def _failed_grasps(low, high, seed):
    """Six ratings clipped to ``low`` at outcomes ``2e-4`` apart, and two more (one clipped):
    the start of a grasp run, where every failed grasp is rated the bottom of the scale."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 3, generator=g, dtype=D64)
    x = torch.cat([base + 2e-4 * torch.rand(6, 3, generator=g, dtype=D64), torch.rand(2, 3, generator=g, dtype=D64)])
    values = torch.tensor([0.0] * 7 + [0.04], dtype=D64) * (high - low) + low
    return x, BoundedRatings(torch.arange(8), values, low=low, high=high)


@pytest.mark.parametrize("seed", [7, 8])
def test_clipped_ratings_at_near_duplicate_outcomes_keep_the_noise_in_the_scales_units(seed):
    """Clipped ratings carry no information about the rating noise; the noise stays near its
    prior's mode in the scale's units (LogNormal(-4, 1) on sigma_n^2 / u^2, u = (high - low) /
    sqrt(12) the spread of a rating even on the scale: mode u exp(-5/2)), not a fraction of the
    clipped values' spread, and the mean at the failures says "at most low", within half a range."""
    low, high = 0.0, 10.0
    x, bounded = _failed_grasps(low, high, seed)
    model = FeedbackGP(x, bounded=bounded).fit()
    mode = (high - low) / math.sqrt(12.0) * math.exp(-2.5)
    assert mode / 3 < float(model.rating_noise) < 3 * mode
    with torch.no_grad():
        mean = model.posterior(x[:6]).mean.squeeze(-1)
    assert bool((mean <= low + 0.05 * (high - low)).all()) and bool((mean >= low - 0.5 * (high - low)).all())


def test_bounded_ratings_are_equivariant_under_a_change_of_scale():
    """All ratings clipped to the bottom: [0, 10] and [2, 3] (ratings mapped affinely) give the
    same posterior in the scale's units: the units come from the scale, not from the values. Nor
    does the reward's variation collapse (the evidence of all-"at most low" grows as the
    outputscale shrinks): away from the ratings the posterior's spread is of the scale's order."""
    x, ten = _failed_grasps(0.0, 10.0, 9)
    ten = BoundedRatings(ten.indices, torch.zeros(8, dtype=D64), low=0.0, high=10.0)
    one = BoundedRatings(ten.indices, ten.values / 10 + 2, low=2.0, high=3.0)
    means, stds = [], []
    for bounded in (ten, one):
        model = FeedbackGP(x, bounded=bounded).fit()
        with torch.no_grad():
            posterior = model.posterior(torch.rand(5, 3, generator=torch.Generator().manual_seed(1), dtype=D64))
        scale = bounded.high - bounded.low
        means.append((posterior.mean.squeeze(-1) - bounded.low) / scale)
        stds.append(posterior.variance.squeeze(-1).sqrt() / scale)
    torch.testing.assert_close(means[0], means[1], atol=1e-4, rtol=0)
    torch.testing.assert_close(stds[0], stds[1], atol=1e-4, rtol=0)
    assert bool((stds[0] > 0.05).all()), stds[0]

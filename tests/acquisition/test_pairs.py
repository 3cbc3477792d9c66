"""The information measures of a question and the pair selection with its lambda rule."""

import math

import pytest
import torch
from botorch.acquisition.preference import AnalyticExpectedUtilityOfBestOption

from rewardgp.acquisition import OutcomeLibrary
from rewardgp.acquisition.pairs import (
    bounded_rating_information,
    comparison_information,
    difference_posterior,
    probit_bald,
    rating_information,
    select_pair,
)
from rewardgp.models.feedback_gp import Comparisons, FeedbackGP, Ratings

D64 = torch.float64
MEANS = torch.tensor([0.0, 1.0, -2.0, 0.5, 3.0], dtype=D64)
VARIANCES = torch.tensor([1.0, 4.0, 0.25, 9.0, 0.5], dtype=D64)


def _entropy(p):
    """Entropy (nats) of answer probabilities along the last dimension."""
    return -(p * torch.log(p.clamp_min(1e-300))).sum(-1)


def _monte_carlo(mean, variance, answer_probabilities, *, samples=200_000, seed=0):
    """I(y; z) = H(E p(y | z)) - E H(p(y | z)) over z ~ N(mean, variance), by sampling z."""
    g = torch.Generator().manual_seed(seed)
    z = mean + variance.sqrt() * torch.randn(samples, mean.numel(), generator=g, dtype=D64)
    p = answer_probabilities(z)  # samples x m x answers
    per_sample = _entropy(p.mean(0)) - _entropy(p)  # the second term's mean is E H
    return per_sample.mean(0), per_sample.std(0) / math.sqrt(samples)


@pytest.mark.parametrize("tie_band", [0.0, 0.6])
def test_comparison_information_matches_monte_carlo(tie_band):
    s = 1.3

    def answers(d):
        first, second = torch.special.ndtr((d - tie_band) / s), torch.special.ndtr((-d - tie_band) / s)
        return torch.stack([first, second, 1 - first - second], -1)

    want, se = _monte_carlo(MEANS, VARIANCES, answers)
    got = comparison_information(MEANS, VARIANCES, noise_std=s, tie_band=tie_band)
    assert bool(((got - want).abs() < 4 * se + 1e-4).all()), (got, want, se)


def test_houlsby_closed_form_approximates_bald():
    """Houlsby et al. 2011's closed form is within 0.002 nats of the exact BALD (no ties)."""
    s = 0.7
    exact = comparison_information(MEANS, VARIANCES, noise_std=s)
    closed = probit_bald(MEANS, VARIANCES, noise_std=s)
    torch.testing.assert_close(closed, exact, rtol=0, atol=2e-3)
    assert float(exact.max()) <= math.log(2.0)  # one binary answer: at most a bit


def test_rating_information_is_the_gaussian_channel_and_the_bounded_scale_tends_to_it():
    """On a scale too wide to clip, rounded finely, a rating carries 1/2 log(1 + var / sigma^2)."""
    noise = 0.5
    gaussian = rating_information(VARIANCES, noise)
    torch.testing.assert_close(gaussian, 0.5 * torch.log(1 + VARIANCES / noise**2))
    wide = bounded_rating_information(MEANS, VARIANCES, noise_std=noise, low=-25.0, high=25.0, step=0.02)
    # Rounding to a 25th of the noise loses less than 0.2 % of the information.
    torch.testing.assert_close(wide, gaussian, rtol=2e-3, atol=0)


def test_bounded_rating_information_matches_monte_carlo_and_clipping_loses_information():
    noise, low, high, step = 0.8, 0.0, 4.0, 1.0
    marks = torch.arange(low, high + 0.5, step, dtype=D64)
    inner = 0.5 * (marks[1:] + marks[:-1])

    def answers(f):  # P(rating = each mark | f): clipped, then rounded
        cdf = torch.special.ndtr((inner - f.unsqueeze(-1)) / noise)
        return torch.diff(torch.cat([torch.zeros_like(cdf[..., :1]), cdf, torch.ones_like(cdf[..., :1])], -1), dim=-1)

    want, se = _monte_carlo(MEANS, VARIANCES, answers)
    got = bounded_rating_information(MEANS, VARIANCES, noise_std=noise, low=low, high=high, step=step)
    assert bool(((got - want).abs() < 4 * se + 1e-4).all()), (got, want, se)
    # A reward surely far below the scale is rated 0 whatever it is: nothing to learn.
    far = bounded_rating_information(
        torch.tensor([-30.0], dtype=D64), torch.tensor([4.0], dtype=D64), noise_std=noise, low=low, high=high, step=step
    )
    assert float(far) < 1e-6 and float(got.max()) < float(rating_information(VARIANCES, noise).max())


def _model_and_library():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(12, 2, generator=g, dtype=D64)
    f = torch.sin(3 * x[:, 0]) + x[:, 1]
    model = FeedbackGP(
        x[:4],
        ratings=Ratings(torch.arange(3), f[:3]),
        comparisons=Comparisons(torch.tensor([[3, 0]])),
        rating_noise=0.1,
    )
    library = OutcomeLibrary(2)
    library.add(x, iteration=0)
    return model, library


def test_select_pair_takes_the_best_eubo_among_new_uncertain_pairs():
    model, library = _model_and_library()
    pool = torch.tensor([5, 7, 9, 1])
    s = float(model.comparison_noise)
    selection = select_pair(model, library, pool, noise_std=s, threshold=0.0)
    pairs = [(5, 7), (5, 9), (5, 1), (7, 9), (7, 1), (9, 1)]
    X = library.outcomes[torch.tensor(pairs)]
    with torch.no_grad():
        eubo = AnalyticExpectedUtilityOfBestOption(pref_model=model)(X)
    # EUBO = E max(f_a, f_b) = mu_b + m Phi(m / sd) + sd phi(m / sd), m, sd of d = f_a - f_b.
    m, v = difference_posterior(model, X[:, 0], X[:, 1])
    mu_b = model.posterior(X[:, 1]).mean.reshape(-1)
    z = m / v.sqrt()
    plain = mu_b + m * torch.special.ndtr(z) + v.sqrt() * torch.exp(-0.5 * z**2) / math.sqrt(2 * math.pi)
    torch.testing.assert_close(eubo, plain.detach())
    best = int(torch.argmax(eubo))
    nominee = selection.nominee
    assert selection.reason == "query" and (nominee.first, nominee.second) == pairs[best]
    assert nominee.ratio == pytest.approx(float(v[best].sqrt()) / s)
    # The lambda rule: only pairs with sd(d) / s above lambda; between two ratios, the best of the rest.
    ratios = v.sqrt() / s
    threshold = float(ratios[best]) + 1e-9
    rest = [j for j in range(len(pairs)) if float(ratios[j]) > threshold]
    limited = select_pair(model, library, pool, noise_std=s, threshold=threshold)
    if rest:
        want = max(rest, key=lambda j: float(eubo[j]))
        assert (limited.nominee.first, limited.nominee.second) == pairs[want]
    else:
        assert limited.nominee is None and limited.reason == "certain"
    none = select_pair(model, library, pool, noise_std=s, threshold=float(ratios.max()))
    assert none.nominee is None and none.reason == "certain"


def test_select_pair_skips_pairs_asked_before():
    model, library = _model_and_library()
    pool = torch.tensor([5, 7, 9])
    all_pairs = {(5, 7), (5, 9), (7, 9)}
    first = select_pair(model, library, pool, noise_std=1.0, threshold=0.0).nominee
    asked = {(min(first.first, first.second), max(first.first, first.second))}
    second = select_pair(model, library, pool, noise_std=1.0, threshold=0.0, asked=asked).nominee
    assert (min(second.first, second.second), max(second.first, second.second)) in all_pairs - asked
    done = select_pair(model, library, pool, noise_std=1.0, threshold=0.0, asked=all_pairs)
    assert done.nominee is None and done.reason == "compared"
    alone = select_pair(model, library, torch.tensor([5, 5]), noise_std=1.0, threshold=0.0)
    assert alone.nominee is None and alone.reason == "no candidates"
    with pytest.raises(ValueError, match="threshold must be >= 0"):
        select_pair(model, library, pool, noise_std=1.0, threshold=-1.0)


def test_on_a_bounded_scale_the_lambda_rule_weighs_what_a_rating_would_say():
    """select_query's lambda test on a scale: the sigma/sigma_n of an equally informative raw
    rating. On a scale too wide to clip it is sigma/sigma_n; for rewards surely below the
    scale's bottom a rating ("at most low") says nothing, and nobody is asked."""
    from botorch.acquisition import UpperConfidenceBound

    from rewardgp.acquisition import select_query

    model, library = _model_and_library()
    acquisition = UpperConfidenceBound(model, beta=2.0)
    plain = select_query(model, library, acquisition, threshold=0.5)
    mean, std = model.predict(library.outcomes)
    low, high = float((mean - 12 * std).min()) - 1.0, float((mean + 12 * std).max()) + 1.0
    step = float(model.noise_std) / 25  # marks far finer than the noise: as good as raw
    wide = select_query(
        model, library, acquisition, threshold=0.5, scale=(low, high, (high - low) / round((high - low) / step))
    )
    assert wide.nominee.index == plain.nominee.index
    assert wide.nominee.ratio == pytest.approx(plain.nominee.std / plain.nominee.noise_std, rel=2e-3)
    above = float((mean + 12 * std).max())
    below = select_query(model, library, acquisition, threshold=0.5, scale=(above, above + 10.0, None))
    assert below.nominee is None and below.reason == "certain"

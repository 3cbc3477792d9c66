import math

import pytest
import torch

from rewardgp.raters.base import Rater
from rewardgp.raters.expert import DEFAULT_NOISE_FRACTION, ProgrammedExpert, initial_reward_spread
from rewardgp.tasks.base import EpisodicTask, Rollouts


class ConstantTask(EpisodicTask):
    """A stand-in task whose true reward is the first outcome feature (cheap, exact)."""

    context_dim, parameter_dim, outcome_dim = 1, 2, 1

    def sample_contexts(self, n, *, generator):
        return torch.rand(n, 1, generator=generator, dtype=torch.float64)

    def context_features(self, contexts):
        return torch.cat([torch.ones_like(contexts), contexts], -1)

    def initial_policy(self):
        return torch.zeros(2, 2, dtype=torch.float64), torch.diag(torch.tensor([4.0, 1.0], dtype=torch.float64))

    def execute(self, contexts, parameters):
        return Rollouts(contexts, parameters, parameters[:, :1].clone())

    def true_reward(self, rollouts):
        return rollouts.outcomes[:, 0]

    def plot(self, rollouts, *, ax=None):
        raise NotImplementedError


def rollouts_with_rewards(rewards: torch.Tensor) -> Rollouts:
    n = rewards.shape[0]
    return Rollouts(torch.zeros(n, 1, dtype=torch.float64), torch.zeros(n, 2, dtype=torch.float64), rewards[:, None])


def test_is_a_rater():
    assert isinstance(ProgrammedExpert(ConstantTask(), noise_std=0.1), Rater)


def test_noise_statistics():
    rewards = torch.linspace(-3, 1, 20_000, dtype=torch.float64)
    expert = ProgrammedExpert(ConstantTask(), noise_std=0.5, generator=torch.Generator().manual_seed(3))
    ratings = expert.rate(rollouts_with_rewards(rewards))
    assert ratings.shape == (20_000,) and ratings.dtype == torch.float64
    residual = ratings - rewards
    # mean 0 and std 0.5 within a few standard errors (se of mean 0.0035, of std 0.0025)
    assert abs(float(residual.mean())) < 0.015
    assert abs(float(residual.std()) - 0.5) < 0.012
    # Gaussian: about 68.3 % within one std
    assert abs(float((residual.abs() < 0.5).double().mean()) - 0.6827) < 0.015


def test_zero_noise_rates_the_true_reward():
    rewards = torch.tensor([-2.0, 0.5, 3.0], dtype=torch.float64)
    assert torch.equal(ProgrammedExpert(ConstantTask(), noise_std=0.0).rate(rollouts_with_rewards(rewards)), rewards)


def test_scale_mapping_clipping_and_rounding():
    rewards = torch.tensor([-10.0, -7.5, -5.0, -2.4, 0.0, 3.0, -20.0], dtype=torch.float64)
    r = rollouts_with_rewards(rewards)
    mapped = ProgrammedExpert(ConstantTask(), noise_std=0.0, scale=(0, 10), reward_range=(-10.0, 0.0)).rate(r)
    torch.testing.assert_close(mapped, torch.tensor([0.0, 2.5, 5.0, 7.6, 10.0, 10.0, 0.0], dtype=torch.float64))
    rounded = ProgrammedExpert(
        ConstantTask(), noise_std=0.0, scale=(0, 10), reward_range=(-10.0, 0.0), rounding=True
    ).rate(r)
    assert rounded.tolist() == [0.0, 2.0, 5.0, 8.0, 10.0, 10.0, 0.0]  # round half to even at 2.5
    # another scale: one to five stars
    stars = ProgrammedExpert(ConstantTask(), noise_std=0.0, scale=(1, 5), reward_range=(-10.0, 0.0), rounding=True)
    assert stars.rate(r).tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 5.0, 1.0]


def test_noise_comes_before_the_mapping():
    rewards = torch.full((20_000,), -5.0, dtype=torch.float64)
    expert = ProgrammedExpert(ConstantTask(), noise_std=1.0, scale=(0, 10), reward_range=(-10.0, 0.0))
    ratings = expert.rate(rollouts_with_rewards(rewards))
    assert abs(float(ratings.std()) - 1.0) < 0.03  # one reward unit is one scale unit here
    assert ratings.min() >= 0 and ratings.max() <= 10
    rounded = ProgrammedExpert(
        ConstantTask(), noise_std=1.0, scale=(0, 10), reward_range=(-10.0, 0.0), rounding=True
    ).rate(rollouts_with_rewards(rewards))
    assert set(rounded.unique().tolist()) <= set(range(11)) and len(rounded.unique()) >= 5


def test_same_seed_same_ratings_and_resume():
    rewards = torch.randn(50, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    r = rollouts_with_rewards(rewards)
    a = ProgrammedExpert(ConstantTask(), noise_std=0.3, generator=torch.Generator().manual_seed(7))
    b = ProgrammedExpert(ConstantTask(), noise_std=0.3, generator=torch.Generator().manual_seed(7))
    c = ProgrammedExpert(ConstantTask(), noise_std=0.3, generator=torch.Generator().manual_seed(8))
    first = a.rate(r)
    assert torch.equal(first, b.rate(r))
    assert not torch.equal(first, c.rate(r))
    assert not torch.equal(first, a.rate(r))  # fresh noise on a second asking
    # a restored state continues the same stream
    state = a.state_dict()
    expected = a.rate(r)
    d = ProgrammedExpert(ConstantTask(), noise_std=0.3, generator=torch.Generator().manual_seed(99))
    d.load_state_dict(state)
    assert torch.equal(d.rate(r), expected)


def test_default_noise_is_a_fraction_of_the_initial_spread():
    task = ConstantTask()
    # the reward is omega_1 ~ N(0, 4): spread 2
    mean, std = initial_reward_spread(task, rollouts=20_000)
    assert abs(mean) < 0.05 and abs(std - 2.0) < 0.05
    expert = ProgrammedExpert(task)
    assert expert.noise_std == pytest.approx(DEFAULT_NOISE_FRACTION * initial_reward_spread(task)[1])
    assert expert.noise_std == pytest.approx(DEFAULT_NOISE_FRACTION * 2.0, rel=0.1)
    assert 0.05 <= DEFAULT_NOISE_FRACTION <= 0.10


def test_via_point_task_default_noise():
    from rewardgp.tasks.via_point import ViaPointTask

    task = ViaPointTask()
    expert = ProgrammedExpert(task, scale=(0, 10), rounding=True)  # the task supplies reward_range
    _, spread = initial_reward_spread(task)
    assert 0.05 * spread <= expert.noise_std <= 0.10 * spread
    g = torch.Generator().manual_seed(0)
    contexts = task.sample_contexts(8, generator=g)
    W0, _ = task.initial_policy()
    ratings = expert.rate(task.execute(contexts, task.context_features(contexts) @ W0.T))
    assert ratings.shape == (8,) and set(ratings.tolist()) <= set(float(i) for i in range(11))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"noise_std": -1.0}, "noise_std"),
        ({"noise_std": math.nan}, "noise_std"),
        ({"noise_std": 0.1, "scale": (10, 0), "reward_range": (-1, 0)}, "scale"),
        ({"noise_std": 0.1, "scale": (0, 10)}, "reward_range"),
        ({"noise_std": 0.1, "scale": (0, 10), "reward_range": (0, 0)}, "reward_range"),
        ({"noise_std": 0.1, "reward_range": (-1, 0)}, "scale"),
        ({"noise_std": 0.1, "rounding": True}, "rounding"),
        ({"noise_std": 0.1, "scale": (0, 2.5), "reward_range": (-1, 0), "rounding": True}, "integers"),
    ],
)
def test_bad_configuration(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ProgrammedExpert(ConstantTask(), **kwargs)


def test_bad_inputs():
    expert = ProgrammedExpert(ConstantTask(), noise_std=0.1)
    with pytest.raises(ValueError, match="Rollouts"):
        expert.rate(torch.zeros(3, 1))
    with pytest.raises(ValueError, match="finite"):
        expert.rate(rollouts_with_rewards(torch.tensor([0.0, math.inf], dtype=torch.float64)))
    with pytest.raises(ValueError, match="EpisodicTask"):
        ProgrammedExpert(object(), noise_std=0.1)


# ---------------------------------------------------------------------- comparisons
def _phi(x):
    return 0.5 * (1 + math.erf(x / math.sqrt(2)))


def test_without_noise_it_prefers_the_higher_true_reward():
    a = torch.tensor([0.3, -1.0, 2.0, 0.5], dtype=torch.float64)
    b = torch.tensor([0.1, -0.5, 2.0, 0.5 + 1e-12], dtype=torch.float64)
    expert = ProgrammedExpert(ConstantTask(), noise_std=0.0)
    answers = expert.compare(rollouts_with_rewards(a), rollouts_with_rewards(b))
    assert answers.dtype == torch.float64 and answers.tolist() == [1.0, -1.0, 0.0, -1.0]  # equal: about equal
    assert (expert.compare(rollouts_with_rewards(b), rollouts_with_rewards(a)) == -answers).all()


def test_comparisons_use_the_unclipped_scaled_reward():
    # both far below the scale's bottom: both rate 0, yet the closer failure is preferred
    a, b = torch.tensor([-30.0, -12.0], dtype=torch.float64), torch.tensor([-40.0, -11.0], dtype=torch.float64)
    expert = ProgrammedExpert(ConstantTask(), noise_std=0.0, scale=(0, 10), reward_range=(-10.0, 0.0), rounding=True)
    assert expert.rate(rollouts_with_rewards(torch.cat([a, b]))).tolist() == [0.0] * 4
    assert expert.compare(rollouts_with_rewards(a), rollouts_with_rewards(b)).tolist() == [1.0, -1.0]
    # the band is in scale units: 2 scale units are 4 reward units on 0 .. 10 over a range of 20
    banded = ProgrammedExpert(ConstantTask(), noise_std=0.0, scale=(0, 10), reward_range=(-20.0, 0.0), tie_band=2.0)
    assert banded.units_per_reward == 0.5
    d = torch.tensor([3.9, 4.1, -3.9, -4.1], dtype=torch.float64)
    answers = banded.compare(rollouts_with_rewards(d), rollouts_with_rewards(torch.zeros(4, dtype=torch.float64)))
    assert answers.tolist() == [0.0, 1.0, 0.0, -1.0]


def _frequencies(expert, d, n):
    first = rollouts_with_rewards(d.repeat_interleave(n))
    second = rollouts_with_rewards(torch.zeros(d.shape[0] * n, dtype=torch.float64))
    answers = expert.compare(first, second).reshape(d.shape[0], n)
    return [(answers == code).double().mean(1) for code in (1.0, -1.0, 0.0)]


def test_preference_frequency_is_the_probit_of_the_difference():
    # P(first better) = Phi(d / (sqrt(2) sigma)), sigma the noise on each reward (in scale units)
    d = torch.tensor([-0.6, -0.2, 0.0, 0.1, 0.3, 0.8], dtype=torch.float64)
    n, noise = 20_000, 0.25
    expert = ProgrammedExpert(ConstantTask(), noise_std=noise, generator=torch.Generator().manual_seed(5))
    better, worse, equal = _frequencies(expert, d, n)
    for k, dk in enumerate(d.tolist()):
        p = _phi(dk / (math.sqrt(2) * noise))
        assert abs(float(better[k]) - p) < 4.5 * math.sqrt(p * (1 - p) / n) + 1e-9, (dk, float(better[k]), p)
    assert float(equal.sum()) == 0.0 and torch.allclose(better + worse, torch.ones_like(better))
    # on a scale the noise scales with it: 0 .. 10 over a reward range of 5 doubles both d and sigma
    scaled = ProgrammedExpert(
        ConstantTask(),
        noise_std=noise,
        scale=(0, 10),
        reward_range=(-5.0, 0.0),
        generator=torch.Generator().manual_seed(5),
    )
    assert torch.equal(_frequencies(scaled, d, n)[0], better)  # the same draws, the same answers


def test_about_equal_frequency_is_the_band_probability():
    # P(equal) = Phi((band - d) / s) - Phi((-band - d) / s), s = sqrt(2) sigma
    d = torch.tensor([0.0, 0.15, 0.4], dtype=torch.float64)
    n, noise, band = 20_000, 0.2, 0.1
    expert = ProgrammedExpert(
        ConstantTask(), noise_std=noise, tie_band=band, generator=torch.Generator().manual_seed(1)
    )
    better, worse, equal = _frequencies(expert, d, n)
    s = math.sqrt(2) * noise
    for k, dk in enumerate(d.tolist()):
        probabilities = (
            1 - _phi((band - dk) / s),
            _phi((-band - dk) / s),
            _phi((band - dk) / s) - _phi((-band - dk) / s),
        )
        for freq, p in zip((better, worse, equal), probabilities, strict=True):
            assert abs(float(freq[k]) - p) < 4.5 * math.sqrt(p * (1 - p) / n) + 1e-9, (dk, float(freq[k]), p)


def test_same_seed_same_comparisons_and_ratings_after_them_and_resume():
    g = torch.Generator().manual_seed(2)
    a = rollouts_with_rewards(torch.randn(40, generator=g, dtype=torch.float64))
    b = rollouts_with_rewards(torch.randn(40, generator=g, dtype=torch.float64))

    def expert(seed):
        return ProgrammedExpert(
            ConstantTask(), noise_std=0.5, tie_band=0.1, generator=torch.Generator().manual_seed(seed)
        )

    one, two = expert(7), expert(7)
    assert torch.equal(one.compare(a, b), two.compare(a, b))
    assert torch.equal(one.rate(a), two.rate(a))  # ratings after comparisons: the same stream
    assert not torch.equal(expert(7).rate(a), one.rate(a))  # and the comparisons did draw from it
    state = one.state_dict()
    expected_pairs, expected_ratings = one.compare(a, b), one.rate(b)
    resumed = expert(99)
    resumed.load_state_dict(state)
    assert torch.equal(resumed.compare(a, b), expected_pairs) and torch.equal(resumed.rate(b), expected_ratings)


@pytest.mark.parametrize("band", [-0.1, math.nan, math.inf, True, "0.1"])
def test_bad_tie_band(band):
    with pytest.raises(ValueError, match="tie_band"):
        ProgrammedExpert(ConstantTask(), noise_std=0.1, tie_band=band)


def test_bad_comparison_inputs():
    expert = ProgrammedExpert(ConstantTask(), noise_std=0.1)
    two = rollouts_with_rewards(torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="as many rollouts"):
        expert.compare(two, rollouts_with_rewards(torch.zeros(3, dtype=torch.float64)))
    with pytest.raises(ValueError, match="second must be a Rollouts"):
        expert.compare(two, torch.zeros(2, 1))
    with pytest.raises(ValueError, match="finite.*of first"):
        expert.compare(rollouts_with_rewards(torch.tensor([0.0, math.nan], dtype=torch.float64)), two)


def test_a_rater_that_only_rates_still_works_and_refuses_to_compare():
    from rewardgp.raters.asker import can_compare

    class OnlyRates(Rater):
        def rate(self, rollouts):
            return rollouts.outcomes[:, 0]

    class DuckCompares:
        def rate(self, rollouts):
            return rollouts.outcomes[:, 0]

        def compare(self, first, second):
            return torch.ones(len(first))

    two = rollouts_with_rewards(torch.tensor([1.0, 2.0], dtype=torch.float64))
    assert OnlyRates().rate(two).tolist() == [1.0, 2.0]
    with pytest.raises(NotImplementedError, match="OnlyRates does not compare"):
        OnlyRates().compare(two, two)
    assert not can_compare(OnlyRates()) and can_compare(ProgrammedExpert(ConstantTask(), noise_std=0.1))
    assert can_compare(DuckCompares()) and not can_compare(object())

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

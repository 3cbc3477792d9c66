"""The loop asking ratings, comparisons or both (issue 14, item 3), without a store."""

import dataclasses
import math

import pytest
import torch
from _toy import NoisyRater, ToyTask

from rewardgp.acquisition import Nominee
from rewardgp.acquisition.pairs import PairNominee, comparison_information
from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.models import RewardGP
from rewardgp.models.feedback_gp import FeedbackGP

SMALL = {"rollouts_per_iteration": 10, "eval_rollouts": 20, "threshold": 1.0, "max_queries_per_iteration": 2}


class ComparingRater(NoisyRater):
    """Rates as NoisyRater; compares by the true reward with probit noise (0.05 on each) and
    answers "about equal" within 0.01."""

    def compare(self, first, second):
        d = self.task.true_reward(first) - self.task.true_reward(second)
        z = d + 0.05 * math.sqrt(2) * torch.randn(d.shape, generator=self.generator, dtype=d.dtype)
        return torch.where(z.abs() < 0.01, torch.zeros_like(z), torch.sign(z))


class ScaledRater(ComparingRater):
    """Ratings clipped to [-3, 0] and rounded to halves, as a person on a scale would give them."""

    scale = (-3.0, 0.0)
    rounding = False

    def rate(self, rollouts):
        return (super().rate(rollouts).clamp(-3.0, 0.0) * 2).round() / 2


class RandomComparer(ComparingRater):
    """A broken comparer: answers by coin flip."""

    def compare(self, first, second):
        return torch.where(torch.rand(len(first), generator=self.generator) < 0.5, 1.0, -1.0).to(torch.float64)


def _run(rater, steps, **kw):
    task = rater.task
    learner = ActiveRewardLearner(task, rater, ActiveConfig(**{**SMALL, **kw}), seed=2)
    initial = learner.evaluate()
    stats = [learner.step() for _ in range(steps)]
    return learner, initial, stats


def test_comparisons_alone_learn_the_reward():
    """From comparisons only (the first two compare random rollouts), the return closes most of
    the distance to 0 within a few iterations; answering at random does not move it."""
    task = ToyTask()
    learner, initial, stats = _run(ComparingRater(task), 4, feedback="comparisons")
    broken, broken_initial, _ = _run(RandomComparer(task), 4, feedback="comparisons")
    assert isinstance(learner.model, FeedbackGP) and not learner.ratings
    assert stats[0].comparison_queries == stats[0].queries >= 2  # two initial comparisons first
    assert all(c.kind == "initial" for c in learner.comparisons[:2])
    assert learner.evaluate() > 0.4 * initial  # initial about -4.1
    assert broken.evaluate() < 0.75 * broken_initial
    assert stats[-1].effort == stats[-1].queries == len(learner.comparisons)


def test_mixed_asks_the_kind_of_more_information_per_effort():
    """Between a rating and a comparison that both pass their lambda rule, the one of higher
    mutual information per unit of effort: the costs tip it; the effort is what they say."""
    task = ToyTask()
    learner, _, stats = _run(ComparingRater(task), 1, feedback="mixed", comparison_cost=0.5)
    assert learner.question_kinds[:2] == ["rating", "rating"]  # the initial ratings set the scale
    assert [q.kind for q in learner.questions()[:2]] == ["initial", "initial"]
    assert learner.effort == len(learner.ratings) + 0.5 * len(learner.comparisons) == stats[-1].effort
    assert stats[-1].rating_queries + stats[-1].comparison_queries == stats[-1].queries == learner.num_queries
    candidates = (learner.library.iterations == 0) & ~learner.library.rated  # the last iteration's
    acquisition = learner._acquisition(candidates, None)
    chosen = {}
    for costs in [(1.0, 1e6), (1e6, 1.0), (1.0, 1.0)]:
        learner.config = dataclasses.replace(learner.config, rating_cost=costs[0], comparison_cost=costs[1])
        chosen[costs] = learner._choose(acquisition, candidates)[0]
    rating, pair = chosen[(1.0, 1e6)], chosen[(1e6, 1.0)]
    assert isinstance(rating, Nominee) and isinstance(pair, PairNominee)
    # At equal costs: the larger information, each computed from its own closed form.
    noise = float(learner.model.noise_std)
    info_rating = 0.5 * math.log1p(rating.std**2 / noise**2)
    info_pair = float(
        comparison_information(
            torch.tensor([pair.mean], dtype=torch.float64),
            torch.tensor([pair.std**2], dtype=torch.float64),
            noise_std=float(learner.model.comparison_noise),
            tie_band=float(learner.model.tie_band),
        )
    )
    assert isinstance(chosen[(1.0, 1.0)], PairNominee if info_pair > info_rating else Nominee)
    assert chosen[(1.0, 1e6)].index == rating.index and chosen[(1e6, 1.0)] == pair


def test_a_known_scale_reads_ratings_as_bounded_and_gaussian_keeps_the_papers_model():
    task = ToyTask()
    bounded, _, _ = _run(ScaledRater(task), 2, likelihood="auto")
    assert bounded.likelihood == "bounded" and isinstance(bounded.model, FeedbackGP)
    assert bounded.model._int_idx.numel() > 0  # the clipped ratings are intervals
    gaussian, _, _ = _run(ScaledRater(task), 2, likelihood="gaussian")
    assert gaussian.likelihood == "gaussian" and type(gaussian.model) is RewardGP
    # Ratings read as Gaussian are today's loop, number for number: a rater without a scale,
    # the default configuration, gives the same policy.
    plain, _, _ = _run(_Unscaled(task), 2)
    assert type(plain.model) is RewardGP
    assert torch.equal(plain.policy.weights, gaussian.policy.weights)
    assert torch.equal(plain.policy.covariance, gaussian.policy.covariance)


class _Unscaled(ScaledRater):
    scale = None


def test_a_resumed_learner_with_comparisons_continues_exactly():
    task = ToyTask()
    straight, _, _ = _run(ComparingRater(task), 4, feedback="mixed", comparison_cost=0.5)
    first, _, _ = _run(ComparingRater(task), 2, feedback="mixed", comparison_cost=0.5)
    state = first.state_dict()
    resumed = ActiveRewardLearner(
        task, ComparingRater(task), ActiveConfig(**{**SMALL, "feedback": "mixed", "comparison_cost": 0.5}), seed=2
    )
    resumed.load_state_dict(state)
    assert resumed.comparisons == first.comparisons and resumed.question_kinds == first.question_kinds
    outcomes = resumed.library.outcomes
    assert torch.equal(resumed.model.predict(outcomes)[0], first.model.predict(outcomes)[0])
    for _ in range(2):
        resumed.step()
    assert resumed.comparisons == straight.comparisons and resumed.ratings == straight.ratings
    assert torch.equal(resumed.policy.weights, straight.policy.weights)
    assert torch.equal(resumed.policy.covariance, straight.policy.covariance)


def test_bad_feedback_settings_are_refused_before_anything_runs():
    task = ToyTask()
    for kw, message in [
        ({"feedback": "votes"}, "feedback must be one of"),
        ({"likelihood": "ordinal"}, "likelihood must be one of"),
        ({"rating_cost": 0.0}, "rating_cost must be a finite number > 0"),
        ({"comparison_cost": math.inf}, "comparison_cost must be a finite number > 0"),
        ({"feedback": "comparisons", "mode": "random"}, "needs mode=active"),
        ({"feedback": "mixed", "acquisition": "epd"}, "acquisition=epd"),
    ]:
        with pytest.raises(ValueError, match=message):
            ActiveConfig(**kw)
    with pytest.raises(ValueError, match="cannot compare"):
        ActiveRewardLearner(task, NoisyRater(task), ActiveConfig(feedback="comparisons"))
    with pytest.raises(ValueError, match="likelihood=bounded needs the rater's scale"):
        ActiveRewardLearner(task, NoisyRater(task), ActiveConfig(likelihood="bounded"))
    with pytest.raises(ValueError, match="model_factory builds a RewardGP"):
        ActiveRewardLearner(
            task, ComparingRater(task), ActiveConfig(feedback="mixed"), model_factory=lambda o, r: RewardGP(o, r)
        )
    with pytest.raises(ValueError, match="acquisition=epd"):
        ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(acquisition="epd", likelihood="bounded"))


def test_a_checkpoint_written_before_feedback_kinds_resumes_as_gaussian_ratings_only():
    task = ToyTask()
    learner, _, _ = _run(NoisyRater(task), 1)
    state = learner.state_dict()
    for key in ("feedback", "likelihood", "rating_cost", "comparison_cost"):
        del state["config"][key]
    for key in ("comparisons", "question_kinds", "likelihood"):
        del state[key]
    again = ActiveRewardLearner(task, NoisyRater(task), ActiveConfig(**SMALL), seed=2)
    again.load_state_dict(state)
    assert again.ratings == learner.ratings and again.question_kinds == ["rating"] * len(learner.ratings)
    mixed = ActiveRewardLearner(task, ComparingRater(task), ActiveConfig(**SMALL, feedback="mixed"), seed=2)
    with pytest.raises(ValueError, match="written before feedback kinds"):
        mixed.load_state_dict(state)

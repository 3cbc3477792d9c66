"""The default likelihood (auto) and resumes: a run keeps reading ratings as its checkpoint did, and
a resumed learner checks its comparisons against the store as it checks its ratings."""

import math
from dataclasses import replace

import pytest
import torch
from _toy import NoisyRater, ToyTask, stop_and_resume

from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.experiments.active import ActiveExperiment, default_run_dir, run
from rewardgp.models import RewardGP
from rewardgp.models.feedback_gp import FeedbackGP
from rewardgp.raters.store import RatingStore, StoreMismatchError

SMALL = {"rollouts_per_iteration": 10, "eval_rollouts": 20, "threshold": 1.0, "max_queries_per_iteration": 2}


class ScaledRater(NoisyRater):
    """Ratings clipped to [-3, 0] (the toy's reward is -||o||^2), as a person on a scale gives them."""

    scale = (-3.0, 0.0)

    def rate(self, rollouts):
        return super().rate(rollouts).clamp(-3.0, 0.0)


class ComparingRater(NoisyRater):
    def compare(self, first, second):
        d = self.task.true_reward(first) - self.task.true_reward(second)
        return torch.sign(d + 0.07 * torch.randn(d.shape, generator=self.generator, dtype=d.dtype))


def test_auto_is_the_default_and_reads_ratings_as_bounded_only_where_it_can():
    task = ToyTask()
    assert ActiveConfig().likelihood == "auto"
    assert ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(**SMALL)).likelihood == "bounded"
    assert ActiveRewardLearner(task, NoisyRater(task), ActiveConfig(**SMALL)).likelihood == "gaussian"
    # where the run needs a RewardGP, auto reads ratings as Gaussian (explicit bounded is refused)
    epd = ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(**SMALL, acquisition="epd"))
    assert (epd.likelihood, epd.feedback_model) == ("gaussian", False)
    own = ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(**SMALL), model_factory=RewardGP)
    assert own.likelihood == "gaussian"
    assert ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(**SMALL, mode="all")).likelihood == "gaussian"
    with pytest.raises(ValueError, match="acquisition=epd"):
        ActiveConfig(acquisition="epd", likelihood="bounded")
    experiment = ActiveExperiment(task="_toy:ToyTask", rater_scale=[-3.0, 0.0], acquisition="epd", run_dir="x")
    assert experiment.resolved_likelihood(scale_known=experiment.scale_known) == "gaussian"
    matern = ActiveExperiment(task="_toy:ToyTask", rater_scale=[-3.0, 0.0], model="matern", run_dir="x")
    assert not matern.uses_feedback_model(scale_known=True, reward_gp=True)
    with pytest.raises(ValueError, match="learns a FeedbackGP"):
        replace(matern, likelihood="bounded")


def test_a_checkpoint_read_as_gaussian_resumes_as_gaussian_under_auto():
    """A learner on a scale that read ratings as Gaussian (likelihood=gaussian, the default before
    auto) resumed by the default configuration goes on with Gaussian ratings, step for step."""
    task = ToyTask()
    old = ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(**SMALL, likelihood="gaussian"), seed=4)
    old.step()
    state = old.state_dict()
    again = ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(**SMALL), seed=4)
    assert again.likelihood == "bounded"
    again.load_state_dict(state)
    again.rater.load_state_dict(old.rater.state_dict())
    assert (again.likelihood, again.scale, again.feedback_model) == ("gaussian", None, False)
    assert type(again.model) is RewardGP
    assert vars(again.step()) == vars(old.step())
    assert torch.equal(again.policy.weights, old.policy.weights)
    assert again.state_dict()["likelihood"] == "gaussian"
    # one that read them as bounded cannot go on without the scale
    bounded = ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(**SMALL, refit_limit=1), seed=4)
    bounded.step()
    with pytest.raises(ValueError, match="read ratings as bounded"):
        ActiveRewardLearner(task, NoisyRater(task), ActiveConfig(**SMALL, refit_limit=1), seed=4).load_state_dict(
            bounded.state_dict()
        )


def test_a_run_directory_bound_before_auto_resumes_reading_ratings_as_gaussian(tmp_path):
    """The run directory of a run on a scale with Gaussian ratings (bound without the key, as every
    run before auto) is the default one under auto too, and resumes with Gaussian ratings to the end
    an uninterrupted Gaussian run reaches."""
    task = ToyTask()
    base = ActiveExperiment(
        task="_toy:ToyTask",
        rater_scale=[-3.0, 0.0],
        likelihood="gaussian",
        iterations=2,
        plot_every=0,
        progress=False,
        oracle=False,
        seed=5,
        **SMALL,
    )
    assert "likelihood" not in base.bound() and replace(base, likelihood="auto").bound()["likelihood"] == "auto"
    assert default_run_dir(replace(base, likelihood="auto")) == default_run_dir(base)
    straight = run(replace(base, run_dir=str(tmp_path / "straight")), task=task, rater=ScaledRater(task))

    again = stop_and_resume(base, tmp_path / "stopped", make_rater=ScaledRater, likelihood="auto")
    assert again.summary.likelihood == "gaussian" and again.history == straight.history


def test_a_resume_checks_its_comparisons_against_the_store(tmp_path):
    """A checkpoint whose comparisons the store does not hold (another run's store, or one edited) is
    refused on resume, as one whose ratings it does not hold is."""
    task = ToyTask()
    config = ActiveConfig(**SMALL, feedback="comparisons", refit_limit=1)
    with RatingStore(tmp_path / "a.sqlite") as store:
        learner = ActiveRewardLearner(task, ComparingRater(task), config, seed=6, store=store)
        learner.step()
        learner.step()
        state = learner.state_dict()
        assert state["comparisons"] and not state["ratings"]  # only comparisons: ratings verify nothing here
        fine = ActiveRewardLearner(task, ComparingRater(task), config, seed=6, store=store)
        fine.load_state_dict(state)  # the store that belongs to it
        flipped = {**state, "comparisons": [dict(c) for c in state["comparisons"]]}
        first = flipped["comparisons"][0]
        first["answer"] = -first["answer"] if not math.isnan(first["answer"]) else 1.0
        with pytest.raises(StoreMismatchError, match="the store does not belong to this checkpoint"):
            ActiveRewardLearner(task, ComparingRater(task), config, seed=6, store=store).load_state_dict(flipped)
        fewer = {**state, "comparisons": state["comparisons"][1:], "question_kinds": state["question_kinds"][1:]}
        with pytest.raises(StoreMismatchError, match="that the checkpoint lacks"):
            ActiveRewardLearner(task, ComparingRater(task), config, seed=6, store=store).load_state_dict(fewer)


def test_a_feedback_gp_learner_on_a_scale_reads_bounded_ratings():
    task = ToyTask()
    learner = ActiveRewardLearner(task, ScaledRater(task), ActiveConfig(**SMALL, refit_limit=1), seed=4)
    learner.step()
    assert isinstance(learner.model, FeedbackGP)
    bounded = learner.model.feedback["bounded"]
    assert (bounded.low, bounded.high) == (-3.0, 0.0) and learner.model.feedback["ratings"] is None

"""Reward transfer with a FeedbackGP: a run's saved reward_model.pt (comparisons, bounded ratings)
starts another run, whose refits keep the transferred feedback before their own."""

from dataclasses import replace

import pytest
import torch
from _toy import NoisyRater, ToyTask, small_run, stop_and_resume

from rewardgp.experiments.active import run
from rewardgp.models.feedback_gp import FeedbackGP
from rewardgp.models.io import load_reward_model

BASE = small_run(iterations=2, seed=3)


class ComparingRater(NoisyRater):
    """Compares by the true reward with probit noise."""

    def compare(self, first, second):
        d = self.task.true_reward(first) - self.task.true_reward(second)
        return torch.sign(d + 0.07 * torch.randn(d.shape, generator=self.generator, dtype=d.dtype))


class ScaledRater(NoisyRater):
    """Rates on the scale [-8, 0], clipped, as a person would (the toy's reward is -||o||^2)."""

    scale = (-8.0, 0.0)

    def rate(self, rollouts):
        return super().rate(rollouts).clamp(-8.0, 0.0)


def x_queries():
    return torch.randn(7, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A comparisons run; its reward_model.pt holds the FeedbackGP it learned."""
    task = ToyTask()
    run_dir = tmp_path_factory.mktemp("source")
    result = run(replace(BASE, feedback="comparisons", run_dir=str(run_dir)), task=task, rater=ComparingRater(task))
    return result.learner.model, run_dir / "reward_model.pt"


def test_the_run_saves_its_feedback_gp_and_it_loads_exactly(source):
    model, path = source
    assert isinstance(model, FeedbackGP) and path.is_file()
    loaded = load_reward_model(path)
    for u, v in zip(model.predict(x_queries()), loaded.predict(x_queries()), strict=True):
        assert (u - v).abs().max() <= 1e-10


def test_the_transferred_reward_alone_drives_the_policy(source, tmp_path):
    _, path = source
    task = ToyTask()
    config = replace(BASE, reward_model=str(path), max_queries_per_iteration=0, run_dir=str(tmp_path))
    result = run(config, task=task, rater=NoisyRater(task))
    assert result.learner.num_queries == 0
    assert torch.equal(result.learner.model.predict(x_queries())[0], load_reward_model(path).predict(x_queries())[0])


def test_new_ratings_join_the_transferred_comparisons_and_a_resume_agrees(source, tmp_path):
    model, path = source
    task = ToyTask()
    # refit_limit=1: the transferred hyperparameters are kept (no fit; the data path is the same)
    config = replace(BASE, reward_model=str(path), refit_limit=1, run_dir=str(tmp_path / "straight"))
    first = run(config, task=task, rater=NoisyRater(task))
    learned = first.learner.model
    n0 = model.points.shape[0]
    assert isinstance(learned, FeedbackGP) and first.learner.library.num_rated > 0
    assert torch.equal(learned.points[:n0], model.points)  # the transferred points first
    assert learned.num_observations == model.num_observations + first.learner.library.num_rated
    assert learned.feedback["comparisons"].pairs.shape[0] == model.feedback["comparisons"].pairs.shape[0]
    assert first.summary.likelihood == "gaussian"

    again = stop_and_resume(config, tmp_path / "stopped")
    assert again.history == first.history
    assert torch.equal(again.learner.model.predict(x_queries())[0], learned.predict(x_queries())[0])


def test_bounded_ratings_transfer_on_their_scale_and_another_scale_is_refused(tmp_path):
    task = ToyTask()
    base = replace(BASE, iterations=1, likelihood="bounded", rater_scale=[-8.0, 0.0])
    run(replace(base, run_dir=str(tmp_path / "a")), task=task, rater=ScaledRater(task))
    path = tmp_path / "a" / "reward_model.pt"
    assert load_reward_model(path).feedback["bounded"].low == -8.0
    second = run(replace(base, reward_model=str(path), run_dir=str(tmp_path / "b")), task=task, rater=ScaledRater(task))
    assert second.learner.model.feedback["bounded"].values.numel() > load_reward_model(path).num_observations

    class OtherScale(ScaledRater):
        scale = (-10.0, 0.0)

    with pytest.raises(ValueError, match="on the scale"):
        run(replace(base, reward_model=str(path), run_dir=str(tmp_path / "c")), task=task, rater=OtherScale(task))


def test_a_feedback_gp_to_start_from_refuses_another_model(source, tmp_path):
    _, path = source
    task = ToyTask()
    config = replace(BASE, reward_model=str(path), model="matern", run_dir=str(tmp_path))
    with pytest.raises(ValueError, match="learns a FeedbackGP"):
        run(config, task=task, rater=NoisyRater(task))

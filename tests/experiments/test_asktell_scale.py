"""Ask/tell on a rating scale: the session's ``scale`` reaches the learner, so that its default
likelihood (auto) reads the answers as bounded ratings, as the loop with a rater on that scale does."""

import pytest
import torch
from _toy import ToyTask

from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.experiments.asktell import AskTellConfig, AskTellSession
from rewardgp.models.feedback_gp import FeedbackGP
from rewardgp.raters.store import RatingStore

TASK = ToyTask()
SCALE = [-3.0, 0.0]
LOOP = {"rollouts_per_iteration": 8, "threshold": 0.5, "max_queries_per_iteration": 2, "refit_limit": 1}


def rating(outcome):
    """The person: minus the squared distance, clipped to the scale."""
    return min(max(-sum(v * v for v in outcome), SCALE[0]), SCALE[1])


class ScaledPerson:
    """The same person for the loop, on the same scale."""

    scale = tuple(SCALE)

    def rate(self, rollouts):
        return torch.tensor([rating(o) for o in rollouts.outcomes.tolist()], dtype=torch.float64)


def session_config(scale=SCALE, **loop):
    return AskTellConfig.from_json(
        {
            "context_dim": 1,
            "parameter_dim": 3,
            "outcome_dim": 3,
            "initial_covariance": [0.5, 0.5, 0.5],
            "context_low": [-1.0],
            "context_high": [1.0],
            "scale": scale,
            "seed": 3,
            "iterations": 2,
            "loop": {**LOOP, **loop},
        }
    )


def drive(session):
    while session.phase != "done":
        if session.phase == "ask":
            batch = session.ask()
            session.tell(batch.batch_id, TASK.execute(batch.contexts, batch.parameters).outcomes)
        for q in session.questions():
            session.answer(q.query.query_id, rating(q.outcome))


def test_a_session_on_a_scale_reads_bounded_ratings_as_the_loop_does(tmp_path):
    loop = ActiveConfig(**LOOP)  # likelihood=auto, the default
    with RatingStore(tmp_path / "loop.sqlite") as store:
        learner = ActiveRewardLearner(TASK, ScaledPerson(), loop, seed=3, store=store)
        steps = [learner.step() for _ in range(2)]
    assert learner.likelihood == "bounded"
    with AskTellSession(tmp_path / "session", session_config()) as session:
        assert session.learner.likelihood == "bounded"
        drive(session)
        assert session.history == [dict(vars(s)) for s in steps]
        assert torch.equal(session.policy.weights, learner.policy.weights)
        model = session.learner.model
        assert isinstance(model, FeedbackGP) and model.feedback["bounded"].low == SCALE[0]
    with AskTellSession.open(tmp_path / "session") as reopened:  # resumed on the same scale
        assert reopened.learner.likelihood == "bounded" and reopened.iteration == 2


def test_a_session_without_a_scale_reads_gaussian_ratings(tmp_path):
    with AskTellSession(tmp_path / "plain", session_config(scale=None)) as session:
        assert session.config.loop.likelihood == "auto" and session.learner.likelihood == "gaussian"
    with pytest.raises(ValueError, match="likelihood=bounded needs the rater's scale"):
        AskTellSession(tmp_path / "bounded", session_config(scale=None, likelihood="bounded"))

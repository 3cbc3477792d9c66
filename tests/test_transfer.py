"""Reward transfer: a reward model saved on one object starts the learner on another (issue 7)."""

import pytest
import torch

from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.models import DeepKernelRewardGP, RewardGP
from rewardgp.models.io import load_reward_model, reward_model_state, save_reward_model
from rewardgp.raters.expert import ProgrammedExpert
from rewardgp.tasks.grasp import GraspTask


def toy_data(n=25, d=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, d, generator=g, dtype=torch.float64)
    y = torch.sin(3 * x[:, 0]) - x[:, 1] ** 2 + 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
    return x, y


@pytest.mark.parametrize("kind", ["gp", "deep"])
def test_a_saved_model_is_rebuilt_exactly(kind, tmp_path):
    x, y = toy_data()
    if kind == "gp":
        model = RewardGP(x, y, ard=True).fit()
    else:
        model = DeepKernelRewardGP(x, y, generator=torch.Generator().manual_seed(1)).fit(steps=40)
    path = save_reward_model(model, tmp_path / "model.pt")
    loaded = load_reward_model(path)
    assert type(loaded) is type(model)
    queries = torch.rand(50, 4, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    for a, b in zip(model.predict(queries), loaded.predict(queries), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(loaded.outcomes, x) and torch.equal(loaded.ratings, y)
    assert float(loaded.noise_std) == float(model.noise_std)
    if kind == "deep":
        return
    # the loaded model goes on learning like the saved one
    more_x, more_y = toy_data(n=5, seed=3)
    refit_a = model.refit(torch.cat([x, more_x]), torch.cat([y, more_y]))
    refit_b = loaded.refit(torch.cat([x, more_x]), torch.cat([y, more_y]))
    torch.testing.assert_close(refit_a.predict(queries)[0], refit_b.predict(queries)[0])


def test_bad_model_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_reward_model(tmp_path / "missing.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a saved reward model"):
        load_reward_model(tmp_path / "other.pt")
    x, y = toy_data()
    state = reward_model_state(RewardGP(x, y))
    state["model"]["name"] = "os:system"
    torch.save(state, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="names the import path 'os:system'"):
        load_reward_model(tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="must be a RewardGP"):
        save_reward_model(torch.nn.Linear(2, 1), tmp_path / "x.pt")


@pytest.fixture(scope="module")
def source_model(tmp_path_factory):
    """The grasp reward learned on the medium box: ten iterations of the loop, rated by the expert."""
    task = GraspTask("box_medium")
    expert = ProgrammedExpert(task, noise_std=0.25, scale=(0, 10), generator=torch.Generator().manual_seed(0))
    # likelihood=gaussian: a RewardGP of the ratings (on this scale the default reads them as bounded, a FeedbackGP)
    learner = ActiveRewardLearner(task, expert, ActiveConfig(eval_rollouts=60, likelihood="gaussian"), seed=0)
    for _ in range(10):
        learner.step()
    path = save_reward_model(learner.model, tmp_path_factory.mktemp("source") / "box_medium.pt")
    return load_reward_model(path)


def test_transfer_with_zero_ratings_beats_the_initial_policy(source_model):
    task = GraspTask("cylinder_medium")  # another shape and size
    config = ActiveConfig(eval_rollouts=60, max_queries_per_iteration=0)

    def learn(model):
        learner = ActiveRewardLearner(task, None, config, seed=5, reward_model=model)  # no rater at all
        before = learner.evaluate()
        for _ in range(8):
            learner.step()
        assert learner.num_queries == 0 and learner.model is model
        return before, learner.evaluate()

    before, after = learn(source_model)
    # Controls: the same outcomes with their ratings shuffled. The source's ratings are mostly
    # of good grasps (UCB asks about them), so a shuffle sometimes still points the right way
    # (here 0.5-7.9 over five shuffles); on average it does not.
    controls = []
    for k in range(5):
        order = torch.randperm(source_model.ratings.numel(), generator=torch.Generator().manual_seed(k))
        controls.append(learn(RewardGP(source_model.outcomes, source_model.ratings[order]).fit())[1])
    assert before < 2.5  # the initial policy's mean grasp fails on the cylinder too
    assert after > 6.0, (before, after)
    assert after > sum(controls) / len(controls) + 2.0, (after, controls)


def test_new_ratings_are_added_to_the_transferred_ones_and_resume_exactly(source_model):
    task = GraspTask("box_small")
    config = ActiveConfig(eval_rollouts=20, threshold=0.0, top_k=30, max_queries_per_iteration=2)
    expert = ProgrammedExpert(task, noise_std=0.25, scale=(0, 10), generator=torch.Generator().manual_seed(4))
    learner = ActiveRewardLearner(task, expert, config, seed=4, reward_model=source_model)
    learner.step()
    prior = source_model.ratings.numel()
    assert learner.num_queries == 2 and all(r.kind == "query" for r in learner.ratings)  # no initial ratings
    assert learner.model.ratings.numel() == prior + 2
    assert torch.equal(learner.model.ratings[:prior], source_model.ratings)
    state = learner.state_dict()
    resumed = ActiveRewardLearner(
        task,
        ProgrammedExpert(task, noise_std=0.25, scale=(0, 10), generator=torch.Generator().manual_seed(99)),
        config,
        seed=4,
        reward_model=source_model,
    )
    resumed.load_state_dict(state)
    queries = learner.library.outcomes
    assert torch.equal(resumed.model.predict(queries)[0], learner.model.predict(queries)[0])
    a, b = learner.step(), resumed.step()
    assert a.queries == b.queries and torch.equal(learner.policy.weights, resumed.policy.weights)
    with pytest.raises(ValueError, match="same reward_model"):
        ActiveRewardLearner(task, expert, config, seed=4).load_state_dict(state)


def test_a_reward_model_of_other_outcomes_is_refused():
    x, y = toy_data(d=3)
    with pytest.raises(ValueError, match="7 outcome features"):
        ActiveRewardLearner(GraspTask("box_small"), None, ActiveConfig(), reward_model=RewardGP(x, y))

import json
import math

import pytest
import torch
from _toy import A, NoisyRater, ToyTask, run_toy

from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.experiments.active import ratings_to_close
from rewardgp.policy import LinearGaussianPolicy


def config(**kw):
    base = {"rollouts_per_iteration": 20, "eval_rollouts": 50, "threshold": 1.0}
    base.update(kw)
    return ActiveConfig(**base)


def test_the_loop_learns_from_a_few_ratings(tmp_path):
    task = ToyTask()
    summary = run_toy(
        task, NoisyRater(task), config(), seed=0, iterations=15, run_dir=tmp_path, progress=False, plot_every=0
    )
    assert summary["true_return"] > summary["initial_true_return"] + 0.6 * (
        summary["oracle_true_return"] - summary["initial_true_return"]
    )
    assert summary["gap_closed"] > 0.6
    assert summary["queries"] < 15 * 20 / 2  # far fewer ratings than rollouts
    for name in ("summary.json", "history.json", "checkpoint.pt", "oracle/checkpoint.pt"):
        assert (tmp_path / name).exists()
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_rewards_come_from_the_model_not_the_true_reward():
    task = ToyTask()
    learner = ActiveRewardLearner(task, NoisyRater(task), config(), seed=1)
    learner.step()
    indices = learner.batches[-1][1]
    model_mean = learner.model.predict(learner.library.outcomes[indices])[0]
    assert torch.equal(learner.rewards_for(indices), model_mean)
    oracle = ActiveRewardLearner(task, None, config(mode="oracle"), seed=1)
    oracle.step()
    assert oracle.num_queries == 0 and oracle.model is None


def test_lambda_rule_controls_how_many_questions():
    task = ToyTask()
    never = ActiveRewardLearner(task, NoisyRater(task), config(threshold=1e6, max_queries_per_iteration=5), seed=0)
    always = ActiveRewardLearner(
        task, NoisyRater(task), config(threshold=0.0, max_queries_per_iteration=5, top_k=20), seed=0
    )
    for _ in range(3):
        never.step()
        always.step()
    assert never.num_queries == 2  # the initial ratings only
    assert always.num_queries == 2 + 3 * 5
    rated = always.library.rated
    assert rated.sum() == always.num_queries  # no question asked twice
    ids = [r.rollout_id for r in always.ratings]
    assert len(ids) == len(set(ids))


def test_all_rates_every_rollout():
    task = ToyTask()
    learner = ActiveRewardLearner(task, NoisyRater(task), config(mode="all"), seed=0)
    learner.step()
    learner.step()
    assert learner.num_queries == 40 and bool(learner.library.rated.all())


@pytest.mark.parametrize("acquisition", ["pi", "log_pi", "ei", "log_ei", "ucb", "hedge", "epd", "random"])
def test_each_acquisition_learns_and_never_asks_twice(acquisition):
    task = ToyTask()
    mode = {"mode": "random"} if acquisition == "random" else {"acquisition": acquisition}
    cfg = config(**mode, threshold=0.5, candidates="all", top_k=5)
    learner = ActiveRewardLearner(task, NoisyRater(task), cfg, seed=2)
    initial = learner.evaluate()
    for _ in range(8):
        learner.step()
    ids = [r.rollout_id for r in learner.ratings]
    assert len(ids) == len(set(ids)) and learner.num_queries >= 2
    # The best policy with the covariance learnt has mean W = A (_toy's docstring); all returns
    # on the same evaluation noise. With ratings that are noise, or random rewards for REPS,
    # no acquisition closes half of this gap.
    optimum = learner.evaluate(LinearGaussianPolicy(weights=A, covariance=learner.policy.covariance))
    closed = (learner.evaluate() - initial) / (optimum - initial)
    assert closed > 0.75, (initial, learner.evaluate(), optimum)


def test_same_seed_same_summary(tmp_path):
    task = ToyTask()
    a = run_toy(
        task, NoisyRater(task), config(), seed=4, iterations=4, run_dir=tmp_path / "a", progress=False, plot_every=0
    )
    b = run_toy(
        task, NoisyRater(task), config(), seed=4, iterations=4, run_dir=tmp_path / "b", progress=False, plot_every=0
    )
    assert (tmp_path / "a" / "summary.json").read_text() == (tmp_path / "b" / "summary.json").read_text()
    assert a == b


class Stop(Exception):
    pass


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    task = ToyTask()
    cfg = config(acquisition="hedge")
    run_toy(
        task, NoisyRater(task), cfg, seed=5, iterations=6, run_dir=tmp_path / "straight", progress=False, plot_every=0
    )

    def stop_at_3(learner, stats):
        if learner.iteration == 3:
            raise Stop

    with pytest.raises(Stop):
        run_toy(
            task,
            NoisyRater(task),
            cfg,
            seed=5,
            iterations=6,
            run_dir=tmp_path / "stopped",
            progress=False,
            plot_every=0,
            on_iteration=stop_at_3,
        )
    assert not (tmp_path / "stopped" / "summary.json").exists()
    with pytest.raises(ValueError, match="already holds a run; pass resume=true"):
        run_toy(task, NoisyRater(task), cfg, seed=5, iterations=6, run_dir=tmp_path / "stopped", progress=False)
    # A fresh process: new task and rater objects, everything else from the checkpoint.
    run_toy(
        task,
        NoisyRater(task),
        cfg,
        seed=5,
        iterations=6,
        run_dir=tmp_path / "stopped",
        resume=True,
        progress=False,
        plot_every=0,
    )
    straight = json.loads((tmp_path / "straight" / "summary.json").read_text())
    resumed = json.loads((tmp_path / "stopped" / "summary.json").read_text())
    assert straight == resumed
    assert (tmp_path / "straight" / "history.json").read_text() == (tmp_path / "stopped" / "history.json").read_text()


def test_without_a_store_each_rating_is_recorded_with_what_it_answered():
    task = ToyTask()
    a, b = (ActiveRewardLearner(task, NoisyRater(task), config(), seed=3) for _ in range(2))
    for _ in range(3):
        a.step()
        b.step()
    assert repr(a.ratings) == repr(b.ratings)  # the same seed, the same ratings: no times
    for r in a.ratings:
        index = a.library.index_of(r.rollout_id)
        assert r.query_id is None and math.isnan(r.time) and r.rater == "NoisyRater"
        assert r.outcome == tuple(a.library.outcomes[index].tolist()) and r.value == float(a.library.ratings[index])
    asked = [r for r in a.ratings if r.kind == "query"]
    assert asked and all(r.ratio > 1.0 and math.isfinite(r.acquisition_value) for r in asked)  # lambda = 1


OLD_RATING_KEYS = ("iteration", "rollout_id", "value", "acquisition_value", "ratio", "kind")


def test_a_checkpoint_written_before_ratings_carried_their_question_is_read():
    task = ToyTask()
    learner = ActiveRewardLearner(task, NoisyRater(task), config(), seed=3)
    learner.step()
    learner.step()
    state = learner.state_dict()
    old = {**state, "ratings": [{key: r[key] for key in OLD_RATING_KEYS} for r in state["ratings"]]}
    resumed = ActiveRewardLearner(task, NoisyRater(task, seed=9), config(), seed=3)
    resumed.load_state_dict(old)
    assert repr(resumed.ratings) == repr(learner.ratings)
    learner.step()
    resumed.step()
    assert repr(resumed.ratings) == repr(learner.ratings)


def test_resume_without_a_checkpoint_starts_afresh(tmp_path):
    task = ToyTask()
    s = run_toy(
        task,
        NoisyRater(task),
        config(),
        seed=0,
        iterations=2,
        run_dir=tmp_path,
        resume=True,
        progress=False,
        plot_every=0,
        oracle=False,
    )
    assert s["iterations"] == 2 and s["oracle_true_return"] is None


def test_ratings_to_close():
    history = [
        {"true_return": -10, "queries": 2},
        {"true_return": -5, "queries": 4},
        {"true_return": -1.2, "queries": 7},
    ]
    assert ratings_to_close(history, initial=-10.0, target=-1.0) == 7
    assert ratings_to_close(history, initial=-10.0, target=-1.0, fraction=0.5) == 4
    assert ratings_to_close(history[:2], initial=-10.0, target=-1.0) is None


def test_bad_config():
    with pytest.raises(ValueError, match="acquisition must be one of"):
        ActiveRewardLearner(ToyTask(), None, ActiveConfig(acquisition="thompson"))
    with pytest.raises(ValueError, match="is a mode of the loop, not an acquisition function: pass mode='all'"):
        ActiveConfig(acquisition="all")
    with pytest.raises(ValueError, match="mode must be one of"):
        ActiveConfig(mode="sometimes")
    with pytest.raises(ValueError, match="candidates must be one of"):
        ActiveConfig(candidates="some")
    with pytest.raises(ValueError, match="threshold must be >= 0"):
        ActiveConfig(threshold=-1.0)
    with pytest.raises(ValueError, match="initial_ratings must be >= 2"):
        ActiveConfig(initial_ratings=1)


def test_the_defaults_are_the_readme_s_choice():
    # README: "the default (UCB, lambda = 1.5)" (Results on the via-point task), the argmax among
    # this iteration's rollouts (Where it departs from the papers, 2).
    default = ActiveConfig()
    assert (default.mode, default.acquisition, default.threshold) == ("active", "ucb", 1.5)
    assert (default.candidates, default.top_k) == ("current", 1)


def test_via_point_learns_from_ratings_on_a_tiny_budget():
    from rewardgp.raters.expert import ProgrammedExpert
    from rewardgp.tasks.via_point import ViaPointTask

    task = ViaPointTask()
    rater = ProgrammedExpert(task, generator=torch.Generator().manual_seed(0))
    learner = ActiveRewardLearner(task, rater, ActiveConfig(), seed=0)
    initial = learner.evaluate()
    for _ in range(25):
        learner.step()
    final = learner.evaluate()
    # The initial policy scores about -10; a learner that ignores the ratings stays there.
    assert final > initial + 5.0, (initial, final)
    assert learner.num_queries <= 40


def test_a_custom_acquisition_and_kernel_plug_in():
    from botorch.acquisition import ProbabilityOfImprovement
    from gpytorch.kernels import MaternKernel, ScaleKernel

    from rewardgp.models import RewardGP

    task = ToyTask()
    named = ActiveRewardLearner(task, NoisyRater(task), config(acquisition="pi"), seed=3)
    seen = []

    def my_pi(model, best_f):
        seen.append(float(best_f))
        return ProbabilityOfImprovement(model, best_f=best_f)

    custom = ActiveRewardLearner(task, NoisyRater(task), config(acquisition="my_pi"), seed=3, acquisition_factory=my_pi)
    for _ in range(3):
        named.step()
        custom.step()
    # The same acquisition through the hook asks the same questions, in the same order.
    assert seen and [r.rollout_id for r in custom.ratings] == [r.rollout_id for r in named.ratings]
    assert torch.equal(custom.policy.weights, named.policy.weights)

    matern = ActiveRewardLearner(
        task,
        NoisyRater(task),
        config(),
        seed=3,
        model_factory=lambda o, r: RewardGP(o, r, covar_module=ScaleKernel(MaternKernel(nu=2.5))),
    )
    for _ in range(2):
        matern.step()
    # Refits keep the given kernel.
    assert isinstance(matern.model.covar_module.base_kernel, MaternKernel)
    assert matern.model.outcomes.shape[0] == matern.num_queries


def test_an_acquisition_named_by_import_path_plugs_in():
    task = ToyTask()
    named = ActiveRewardLearner(task, NoisyRater(task), config(acquisition="pi"), seed=3)
    by_path = ActiveRewardLearner(
        task, NoisyRater(task), config(acquisition="rewardgp.acquisition.functions:ProbabilityOfImprovement"), seed=3
    )
    for _ in range(2):
        named.step()
        by_path.step()
    assert [r.rollout_id for r in by_path.ratings] == [r.rollout_id for r in named.ratings]
    with pytest.raises(ValueError, match="cannot import 'nowhere'"):
        ActiveRewardLearner(task, NoisyRater(task), config(acquisition="nowhere:thing"))

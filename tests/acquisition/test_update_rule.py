"""The lambda rule measured against the policy update (``lambda_rule="update"``)."""

import math

import pytest
import torch
from _toy import NoisyRater, ToyTask

from rewardgp.acquisition import OutcomeLibrary, acquisition_factory, incumbent, select_query
from rewardgp.acquisition.pairs import difference_posterior, select_pair
from rewardgp.acquisition.selection import PolicyUpdate, weight_uncertainty
from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.models import RewardGP
from rewardgp.models.feedback_gp import Comparisons, FeedbackGP, Ratings

D64 = torch.float64


def _fitted(seed=0, n=24, rated=7):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=D64)
    library = OutcomeLibrary(2)
    library.add(x, iteration=0)
    for i in range(rated):
        library.rate(i, float(torch.sin(4 * x[i]).sum()))
    model = RewardGP(*library.rated_data()).fit()
    w = torch.softmax(torch.randn(n - rated, generator=g, dtype=D64), 0)
    return library, model, x, w


def test_weight_uncertainty_is_the_sd_of_the_reward_relative_to_the_weighted_mean():
    _, model, x, w = _fitted()
    update = PolicyUpdate(x[7:], w, temperature=0.5)
    got = weight_uncertainty(model, x[:5], update)
    # An independent estimate: posterior samples of f at [o, x], then sd of f(o) - sum_j w_j f(x_j).
    torch.manual_seed(0)
    with torch.no_grad():
        samples = model.posterior(torch.cat([x[:5], x[7:]])).rsample(torch.Size([40_000])).squeeze(-1)
    relative = samples[:, :5] - (samples[:, 5:] @ w).unsqueeze(-1)
    torch.testing.assert_close(got, relative.std(0), rtol=0.02, atol=0.0)
    # All the weight on one sample: the sd of the difference of two rewards (pairs.py's formula).
    one_hot = PolicyUpdate(x[7:], torch.nn.functional.one_hot(torch.tensor(3), 17).to(D64), temperature=0.5)
    _, variance = difference_posterior(model, x[:5], x[10].expand(5, 2))
    torch.testing.assert_close(weight_uncertainty(model, x[:5], one_hot), variance.sqrt())
    # The update's own sample relative to itself alone is certain.
    assert float(weight_uncertainty(model, x[10:11], one_hot)[0]) == pytest.approx(0.0, abs=1e-6)


def test_with_a_policy_update_the_ratio_is_the_smaller_of_the_noise_and_update_ratios():
    reasons = set()
    for seed in range(6):
        library, model, x, w = _fitted(seed)
        acq = acquisition_factory("ucb")(model, incumbent(model, library.rated_data()[0]))
        noise = float(model.noise_std)
        for eta in (1e-3 * noise, noise, 3 * noise, 30 * noise):
            update = PolicyUpdate(x[7:], w, temperature=eta)
            plain = select_query(model, library, acq, threshold=0.0, top_k=24)
            j = plain.nominee.index
            std = model.predict(x[j : j + 1])[1][0]
            sd_w = weight_uncertainty(model, x[j : j + 1], update)[0]
            want = min(float(std) / noise, float(sd_w) / max(noise, eta))
            at = select_query(model, library, acq, threshold=0.0, top_k=24, update=update)
            assert at.nominee.index == j and at.nominee.ratio == pytest.approx(want, rel=1e-8)
            assert at.nominee.update_ratio == pytest.approx(float(sd_w) / max(noise, eta), rel=1e-8)
            # the update never asks where the papers' rule would not: its ratio is at most sigma/sigma_n
            assert at.nominee.ratio <= plain.nominee.ratio + 1e-12
            # lambda just above / below the nominee's ratio
            below = select_query(model, library, acq, threshold=0.999 * want, update=update)
            above = select_query(model, library, acq, threshold=1.001 * want, update=update)
            if below.argmax == j:
                assert below.reason == "query" and below.nominee.index == j
                assert above.nominee is None and above.reason == "certain"
                reasons |= {below.reason, above.reason}
    assert reasons == {"query", "certain"}


def test_a_high_temperature_silences_what_the_noise_rule_would_ask():
    library, model, x, w = _fitted()
    acq = acquisition_factory("ucb")(model, incumbent(model, library.rated_data()[0]))
    plain = select_query(model, library, acq, threshold=1.0)
    assert plain.reason == "query" and plain.nominee.ratio > 1.0  # the case is as built
    sd_w = float(weight_uncertainty(model, x[plain.argmax : plain.argmax + 1], PolicyUpdate(x[7:], w, 1.0))[0])
    hot = PolicyUpdate(x[7:], w, temperature=2 * sd_w)  # its log weight is known to within 1/2
    silent = select_query(model, library, acq, threshold=1.0, update=hot)
    assert silent.nominee is None and silent.reason == "certain"


def test_select_pair_measures_sd_of_the_difference_against_the_larger_of_noise_and_temperature():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(12, 2, generator=g, dtype=D64)
    f = torch.sin(3 * x[:, 0]) + x[:, 1]
    model = FeedbackGP(x[:4], ratings=Ratings(torch.arange(3), f[:3]), comparisons=Comparisons(torch.tensor([[3, 0]])))
    model.fit()
    library = OutcomeLibrary(2)
    library.add(x, iteration=0)
    pool = torch.tensor([5, 7, 9, 1])
    s = float(model.comparison_noise)
    plain = select_pair(model, library, pool, noise_std=s, threshold=0.0)
    cool = select_pair(model, library, pool, noise_std=s, threshold=0.0, temperature=0.5 * s)
    assert (cool.nominee.first, cool.nominee.second) == (plain.nominee.first, plain.nominee.second)
    assert cool.nominee.ratio == pytest.approx(plain.nominee.ratio)  # eta below s: the noise rule
    eta = 4 * s
    hot = select_pair(model, library, pool, noise_std=s, threshold=0.0, temperature=eta)
    assert hot.nominee.ratio == pytest.approx(hot.nominee.std / eta)
    pairs = torch.tensor([(a, b) for k, a in enumerate(pool.tolist()) for b in pool.tolist()[k + 1 :]])
    _, variance = difference_posterior(model, x[pairs[:, 0]], x[pairs[:, 1]])
    largest = float(variance.sqrt().max())
    assert largest / s > largest / eta  # the case is as built: the noise rule would ask at lambda between them
    between = 0.5 * (largest / s + largest / eta)
    assert select_pair(model, library, pool, noise_std=s, threshold=between).reason == "query"
    stopped = select_pair(model, library, pool, noise_std=s, threshold=between, temperature=eta)
    assert stopped.nominee is None and stopped.reason == "certain"
    with pytest.raises(ValueError, match="temperature"):
        select_pair(model, library, pool, noise_std=s, threshold=0.0, temperature=0.0)


def test_policy_update_checks_its_input():
    x = torch.zeros(3, 2, dtype=D64)
    with pytest.raises(ValueError, match="temperature"):
        PolicyUpdate(x, torch.full((3,), 1 / 3, dtype=D64), temperature=-1.0)
    with pytest.raises(ValueError, match="weights"):
        PolicyUpdate(x, torch.ones(2, dtype=D64), temperature=1.0)
    with pytest.raises(ValueError, match="lambda_rule"):
        ActiveConfig(lambda_rule="sometimes")


def test_the_learner_asks_under_the_update_rule_and_resumes():
    task = ToyTask()
    cfg = ActiveConfig(rollouts_per_iteration=20, eval_rollouts=20, threshold=1.0, lambda_rule="update")
    learner = ActiveRewardLearner(task, NoisyRater(task), cfg, seed=0)
    for _ in range(4):
        learner.step()
    queried = [r for r in learner.ratings if r.kind == "query"]
    assert queried and all(r.ratio > 1.0 for r in queried)
    # A checkpoint restores the rule: the resumed learner asks the same questions.
    resumed = ActiveRewardLearner(task, NoisyRater(task), cfg, seed=0)
    resumed.load_state_dict(learner.state_dict())
    learner.step()
    resumed.step()
    assert [r.value for r in resumed.ratings] == [r.value for r in learner.ratings]
    noise_rule = ActiveRewardLearner(task, NoisyRater(task), ActiveConfig(**{**cfg.__dict__, "lambda_rule": "noise"}))
    with pytest.raises(ValueError, match="configuration"):
        noise_rule.load_state_dict(learner.state_dict())
    # A checkpoint written before the key was the papers' rule.
    old = ActiveRewardLearner(task, NoisyRater(task), ActiveConfig(**{**cfg.__dict__, "lambda_rule": "noise"}), seed=0)
    old.step()
    state = old.state_dict()
    del state["config"]["lambda_rule"]
    noise_rule.load_state_dict(state)
    assert math.isfinite(noise_rule.evaluate())

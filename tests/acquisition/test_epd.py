import math

import pytest
import torch

from rewardgp.acquisition import ExpectedPolicyDivergence, evaluate_on, weights_kl
from rewardgp.models import RewardGP
from rewardgp.policy import reps_weights_batch

D64 = torch.float64


def setup(g):
    x = torch.rand(20, 2, generator=g, dtype=D64)
    y = -((x - 0.5) ** 2).sum(-1)
    model = RewardGP(x[:6], y[:6]).fit()
    batch = x[6:]
    phi = torch.cat([torch.ones(14, 1, dtype=D64), batch[:, :1]], 1)
    return model, batch, (lambda r: reps_weights_batch(r, phi, epsilon=0.5))


def test_epd_equals_the_sigma_point_formula_by_hand(generator):
    model, batch, weights_fn = setup(generator)
    epd = ExpectedPolicyDivergence(model, outcomes=batch, weights_fn=weights_fn)
    values = evaluate_on(epd, batch[:3])
    current = weights_fn(model.predict(batch)[0][None])[0]
    for j in range(3):
        mean, std = model.predict(batch[j : j + 1])
        kls = []
        for r in (mean - std, mean + std):
            # Refit-free conditioning: a model that also saw rating r at o_j, same hyperparameters.
            updated = model.add_ratings(batch[j : j + 1], r)
            kls.append(float(weights_kl(weights_fn(updated.predict(batch)[0][None])[0], current)))
        assert float(values[j]) == pytest.approx(0.5 * sum(kls), rel=1e-5, abs=1e-10)


def test_epd_is_small_where_the_model_is_certain(generator):
    model, batch, weights_fn = setup(generator)
    epd = ExpectedPolicyDivergence(model, outcomes=batch, weights_fn=weights_fn)
    rated = evaluate_on(epd, model.outcomes[:3])  # already rated: little left to learn
    unrated = evaluate_on(epd, batch)
    assert float(rated.max()) < float(unrated.max())
    assert (unrated >= 0).all()


def test_weights_kl_closed_form():
    p = torch.tensor([0.5, 0.25, 0.25], dtype=D64)
    q = torch.tensor([1 / 3, 1 / 3, 1 / 3], dtype=D64)

    want = 0.5 * math.log(1.5) + 2 * 0.25 * math.log(0.75)
    assert float(weights_kl(p, q)) == pytest.approx(want, abs=1e-14)
    assert float(weights_kl(q, q)) == 0.0

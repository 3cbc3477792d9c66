import math

import pytest
import torch

from rewardgp.acquisition import GPHedge, acquisition_factory, incumbent
from rewardgp.models import RewardGP

D64 = torch.float64


def test_gains_and_probabilities_by_hand(generator):
    x = torch.rand(25, 2, generator=generator, dtype=D64)
    y = torch.sin(5 * x).sum(-1)
    model = RewardGP(x[:8], y[:8]).fit()
    hedge = GPHedge(eta=0.7, generator=generator)
    assert hedge.names == ["pi", "ei", "ucb"]
    assert torch.allclose(hedge.probabilities(), torch.full((3,), 1 / 3, dtype=D64))

    best = incumbent(model, x[:8])
    chosen = hedge.choose(model, x, best)
    # Each arm's nominee is its own argmax over the candidates.
    for k, name in enumerate(hedge.names):
        values = acquisition_factory(name)(model, best)(x.unsqueeze(-2))
        assert torch.equal(hedge.nominees[k], x[int(values.argmax())])
    assert type(chosen).__name__ in {"ProbabilityOfImprovement", "ExpectedImprovement", "UpperConfidenceBound"}

    nominees = hedge.nominees.clone()
    updated = model.add_ratings(x[8:9], y[8:9], refit=True)
    paid = hedge.update(updated)
    stdv = float(updated.outcome_transform.stdvs)
    expected = [float(updated.predict(nominees[k : k + 1])[0]) / stdv for k in range(3)]
    assert paid.tolist() == pytest.approx(expected, abs=1e-10)
    assert hedge.gains.tolist() == pytest.approx(expected, abs=1e-10)
    z = [math.exp(0.7 * g) for g in expected]
    assert hedge.probabilities().tolist() == pytest.approx([v / sum(z) for v in z], abs=1e-12)


def test_arms_are_drawn_with_their_probabilities():
    hedge = GPHedge(eta=1.0, generator=torch.Generator().manual_seed(0))
    hedge.gains = torch.tensor([0.0, 1.0, -1.0], dtype=D64)
    p = hedge.probabilities()
    draws = torch.multinomial(p, 20000, replacement=True, generator=torch.Generator().manual_seed(1))
    freq = torch.bincount(draws, minlength=3).to(D64) / 20000
    assert torch.allclose(freq, p, atol=0.015)


def test_state_roundtrip_and_errors():
    hedge = GPHedge(eta=2.0)
    hedge.gains = torch.tensor([0.5, -0.5, 1.0], dtype=D64)
    other = GPHedge(eta=2.0)
    other.load_state_dict(hedge.state_dict())
    assert torch.equal(other.gains, hedge.gains)
    with pytest.raises(ValueError, match="eta must be > 0"):
        GPHedge(eta=0.0)
    with pytest.raises(RuntimeError, match="needs a preceding choose"):
        GPHedge().update(None)
    with pytest.raises(ValueError, match="gains must have shape"):
        other.load_state_dict({"gains": torch.zeros(2)})

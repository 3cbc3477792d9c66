import math

import pytest
import torch

from rewardgp.acquisition import GPHedge, incumbent
from rewardgp.models import RewardGP

D64 = torch.float64


def closed_form_nominees(model, rated, candidates):
    """PI, EI and UCB (beta = 2) from the posterior by their formulas, and each one's argmax."""
    best = model.predict(rated)[0].max()
    mean, std = model.predict(candidates)
    z = (mean - best) / std
    pdf = torch.exp(-0.5 * z**2) / math.sqrt(2 * math.pi)
    values = [torch.special.ndtr(z), std * (z * torch.special.ndtr(z) + pdf), mean + math.sqrt(2.0) * std]
    return torch.stack([candidates[int(v.argmax())] for v in values])


def test_gains_follow_hoffman_et_al_over_two_rounds(generator):
    # Hoffman, Brochu, de Freitas 2011, Alg. 2: every arm nominates its argmax, one is followed,
    # then each arm gains the refitted posterior mean at its own nominee: g_k += mu_{t+1}(x_k);
    # p = softmax(eta g). The mean is in units of the rating scale (the class's documented choice).
    x = torch.rand(25, 2, generator=generator, dtype=D64)
    y = torch.sin(5 * x).sum(-1)
    model = RewardGP(x[:8], y[:8]).fit()
    hedge = GPHedge(eta=0.7, generator=generator)
    assert hedge.names == ["pi", "ei", "ucb"]
    assert torch.allclose(hedge.probabilities(), torch.full((3,), 1 / 3, dtype=D64))
    gains = [0.0, 0.0, 0.0]
    for rated in (8, 9):
        want = closed_form_nominees(model, x[:rated], x)
        hedge.choose(model, x, incumbent(model, x[:rated]))
        assert torch.equal(hedge.nominees, want)
        model = model.add_ratings(x[rated : rated + 1], y[rated : rated + 1], refit=True)
        stdv = float(model.outcome_transform.stdvs)
        paid = hedge.update(model)
        for k in range(3):
            gains[k] += float(model.predict(want[k : k + 1])[0]) / stdv
        assert paid.tolist() == pytest.approx([float(model.predict(w[None])[0]) / stdv for w in want], abs=1e-10)
        assert hedge.gains.tolist() == pytest.approx(gains, abs=1e-10)
        z = [math.exp(0.7 * g) for g in gains]
        assert hedge.probabilities().tolist() == pytest.approx([v / sum(z) for v in z], abs=1e-12)
    assert len({round(g, 6) for g in gains}) > 1  # the arms were paid differently


def test_the_drawn_arm_follows_the_probabilities(generator):
    x = torch.rand(25, 2, generator=generator, dtype=D64)
    model = RewardGP(x[:8], torch.sin(5 * x[:8]).sum(-1)).fit()
    best = incumbent(model, x[:8])
    hedge = GPHedge(eta=1.0, generator=torch.Generator().manual_seed(1))
    hedge.gains = torch.tensor([0.0, 1.0, -1.0], dtype=D64)
    z = [math.exp(g) for g in (0.0, 1.0, -1.0)]
    p = [v / sum(z) for v in z]  # 0.245, 0.665, 0.090
    kinds = {"pi": "ProbabilityOfImprovement", "ei": "ExpectedImprovement", "ucb": "UpperConfidenceBound"}
    draws = []
    for _ in range(500):
        chosen = hedge.choose(model, x, best)
        assert type(chosen).__name__ == kinds[hedge.names[hedge.last_arm]]
        draws.append(hedge.last_arm)
    freq = torch.bincount(torch.tensor(draws), minlength=3).to(D64) / len(draws)
    # The standard deviation of each frequency is at most 0.023.
    assert freq.tolist() == pytest.approx(p, abs=0.08)
    assert hedge.gains.tolist() == [0.0, 1.0, -1.0]  # choosing pays nothing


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

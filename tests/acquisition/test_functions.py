import math

import pytest
import torch
from botorch.acquisition import AcquisitionFunction
from botorch.utils.testing import MockModel, MockPosterior

from rewardgp.acquisition import (
    OutcomeLibrary,
    RandomScores,
    acquisition_factory,
    evaluate_on,
    incumbent,
    select_query,
)
from rewardgp.models import RewardGP

D64 = torch.float64


def normal_cdf(z: float) -> float:
    return 0.5 * (1 + math.erf(z / math.sqrt(2)))


def normal_pdf(z: float) -> float:
    return math.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_closed_forms_on_a_known_posterior(dtype):
    # A posterior N(-0.5, 1) with best_f = 0: EI = 0.19780 (BoTorch's own test value).
    mean = torch.tensor([[[-0.5]]], dtype=dtype)
    variance = torch.ones(1, 1, 1, dtype=dtype)
    model = MockModel(MockPosterior(mean=mean, variance=variance))
    x = torch.zeros(1, 1, 1, dtype=dtype)
    best = torch.tensor(0.0, dtype=dtype)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    ei = acquisition_factory("ei")(model, best)(x)
    assert ei.item() == pytest.approx(0.19780, abs=1e-5)
    assert ei.item() == pytest.approx(-0.5 * normal_cdf(-0.5) + normal_pdf(-0.5), abs=tol)
    assert acquisition_factory("pi")(model, best)(x).item() == pytest.approx(normal_cdf(-0.5), abs=tol)
    assert acquisition_factory("log_pi")(model, best)(x).item() == pytest.approx(math.log(normal_cdf(-0.5)), abs=tol)
    assert acquisition_factory("log_ei")(model, best)(x).item() == pytest.approx(math.log(0.1978006), abs=1e-4)
    ucb = acquisition_factory("ucb", beta=4.0)(model, best)(x)
    assert ucb.item() == pytest.approx(-0.5 + 2.0, abs=tol)


def test_values_on_the_library_match_the_gp_posterior(generator):
    x = torch.rand(12, 2, generator=generator, dtype=D64)
    y = torch.cos(3 * x).sum(-1)
    model = RewardGP(x[:6], y[:6]).fit()
    best = incumbent(model, x[:6])
    mean, std = model.predict(x)
    assert best.item() == pytest.approx(float(model.predict(x[:6])[0].max()), abs=1e-12)
    z = (mean - best) / std
    pi = torch.tensor([normal_cdf(float(v)) for v in z], dtype=D64)
    ei = std * (z * pi + torch.tensor([normal_pdf(float(v)) for v in z], dtype=D64))
    assert torch.allclose(evaluate_on(acquisition_factory("pi")(model, best), x), pi, atol=1e-10)
    assert torch.allclose(evaluate_on(acquisition_factory("ei")(model, best), x), ei, atol=1e-10)
    ucb = evaluate_on(acquisition_factory("ucb", beta=2.0)(model, best), x)
    assert torch.allclose(ucb, mean + math.sqrt(2.0) * std, atol=1e-10)
    assert evaluate_on(acquisition_factory("ei")(model, best), x, chunk=5).shape == (12,)


def test_unknown_acquisition_name():
    with pytest.raises(ValueError, match="acquisition must be one of"):
        acquisition_factory("thompson")
    with pytest.raises(ValueError, match="beta must be >= 0"):
        acquisition_factory("ucb", beta=-1.0)


class MostUncertain(AcquisitionFunction):
    """A user's own acquisition function: the posterior standard deviation."""

    def forward(self, X: torch.Tensor) -> torch.Tensor:
        return self.model.posterior(X).variance.sqrt().squeeze(-1).squeeze(-1)


def test_any_botorch_acquisition_function_plugs_in(generator):
    x = torch.rand(30, 2, generator=generator, dtype=D64)
    y = x.sum(-1)
    library = OutcomeLibrary(2)
    library.add(x, iteration=0)
    for i in range(8):
        library.rate(i, float(y[i]))
    model = RewardGP(*library.rated_data()).fit()
    selection = select_query(model, library, MostUncertain(model), threshold=0.0)
    _, std = model.predict(x)
    assert selection.nominee is not None
    assert selection.nominee.index == int(torch.argmax(std))
    assert not bool(library.rated[selection.nominee.index])


def test_random_scores_are_uniform_and_reproducible():
    model = MockModel(MockPosterior(mean=torch.zeros(1, 1, 1, dtype=D64)))
    outcomes = torch.rand(4, 2, dtype=D64)
    scores = RandomScores(model, generator=torch.Generator().manual_seed(3))
    values = evaluate_on(scores, outcomes)
    assert values.shape == (4,) and values.dtype == D64 and bool(((values >= 0) & (values < 1)).all())
    again = evaluate_on(RandomScores(model, generator=torch.Generator().manual_seed(3)), outcomes)
    assert torch.equal(values, again)
    # The nominee, the argmax, is each candidate equally often (sd of a frequency: 0.01).
    wins = torch.stack([evaluate_on(scores, outcomes).argmax() for _ in range(2000)])
    assert torch.allclose(torch.bincount(wins, minlength=4) / 2000.0, torch.full((4,), 0.25), atol=0.05)

import math

import pytest
import torch
from botorch.acquisition import AcquisitionFunction
from botorch.utils.testing import MockModel, MockPosterior

from rewardgp.acquisition import (
    ACQUISITIONS,
    Acquisition,
    ExpectedPolicyDivergence,
    FactoryAcquisition,
    GPHedge,
    evaluate_on,
    incumbent,
    make_acquisition,
)
from rewardgp.models import RewardGP
from rewardgp.policy import reps_weights_batch

D64 = torch.float64


def normal_cdf(z: float) -> float:
    return 0.5 * (1 + math.erf(z / math.sqrt(2)))


def normal_pdf(z: float) -> float:
    return math.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)


class MostUncertain(AcquisitionFunction):
    """A user's own acquisition function: the posterior standard deviation."""

    def forward(self, X: torch.Tensor) -> torch.Tensor:
        return self.model.posterior(X).variance.sqrt().squeeze(-1).squeeze(-1)


def most_uncertain(model, best_f):
    """A user's factory, named by its import path in the tests below."""
    return MostUncertain(model)


def returns_nothing(model, best_f):
    return None


NOT_CALLABLE = 3


def fitted(generator, n=20, rated=6):
    x = torch.rand(n, 2, generator=generator, dtype=D64)
    model = RewardGP(x[:rated], torch.sin(4 * x[:rated]).sum(-1)).fit()
    return model, x


def test_one_list_of_names_and_no_modes():
    assert ACQUISITIONS.names() == ("pi", "log_pi", "ei", "log_ei", "ucb", "hedge", "epd")
    for mode in ("active", "all", "random", "oracle", "custom"):
        assert mode not in ACQUISITIONS
    assert all(line.split(": ", 1)[1] for line in ACQUISITIONS.describe().splitlines())  # each has its help


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_every_analytic_name_builds_its_closed_form(dtype):
    # A posterior N(-0.5, 1) with best_f = 0: EI = 0.19780 (BoTorch's own test value).
    model = MockModel(
        MockPosterior(mean=torch.tensor([[[-0.5]]], dtype=dtype), variance=torch.ones(1, 1, 1, dtype=dtype))
    )
    x = torch.zeros(1, 1, 1, dtype=dtype)
    best = torch.tensor(0.0, dtype=dtype)
    ei = -0.5 * normal_cdf(-0.5) + normal_pdf(-0.5)
    assert ei == pytest.approx(0.19780, abs=1e-5)
    want = {
        "pi": normal_cdf(-0.5),
        "log_pi": math.log(normal_cdf(-0.5)),
        "ei": ei,
        "log_ei": math.log(ei),
        "ucb": -0.5 + math.sqrt(4.0),
    }
    for name, value in want.items():
        acquisition = make_acquisition(name, beta=4.0)
        assert isinstance(acquisition, FactoryAcquisition)
        assert acquisition(model, best)(x).item() == pytest.approx(value, abs=1e-10 if dtype == D64 else 1e-5), name


def test_hedge_is_a_portfolio_whose_ucb_arm_takes_beta(generator):
    model, x = fitted(generator)
    hedge = make_acquisition("hedge", beta=9.0, eta=0.3, generator=torch.Generator().manual_seed(1))
    assert isinstance(hedge, GPHedge) and hedge.names == ["pi", "ei", "ucb"] and hedge.eta == 0.3
    best = incumbent(model, x[:6])
    mean, std = model.predict(x)
    ucb = evaluate_on(hedge.arms["ucb"](model, best), x)
    assert torch.allclose(ucb, mean + 3.0 * std, atol=1e-10)
    chosen = hedge(model, best, candidates=x)
    assert isinstance(chosen, AcquisitionFunction) and hedge.nominees.shape == (3, 2)
    paid = hedge.update(model)
    assert torch.equal(hedge.gains, paid) and paid.shape == (3,)
    restored = make_acquisition("hedge")
    restored.load_state_dict(hedge.state_dict())
    assert torch.equal(restored.gains, hedge.gains)
    with pytest.raises(ValueError, match="needs the candidates"):
        hedge(model, best)


def test_epd_by_name_is_epd_of_the_batch(generator):
    model, x = fitted(generator)
    batch = x[6:]
    phi = torch.cat([torch.ones(14, 1, dtype=D64), batch[:, :1]], 1)

    def weights_fn(r):
        return reps_weights_batch(r, phi, epsilon=0.5)

    epd = make_acquisition("epd")
    best = incumbent(model, x[:6])
    by_name = evaluate_on(epd(model, best, candidates=x, batch=batch, weights_fn=weights_fn), x[:4])
    direct = evaluate_on(ExpectedPolicyDivergence(model, outcomes=batch, weights_fn=weights_fn), x[:4])
    assert torch.allclose(by_name, direct, atol=1e-12) and bool((direct > 0).all())
    with pytest.raises(ValueError, match="needs the batch the policy update weighs"):
        epd(model, best, candidates=x)


def test_stateless_acquisitions_keep_nothing(generator):
    model, _ = fitted(generator)
    ei = make_acquisition("ei")
    assert isinstance(ei, Acquisition)
    assert ei.update(model) is None and ei.state_dict() == {}


def test_your_own_factory_by_import_path(generator):
    model, x = fitted(generator)
    mine = make_acquisition(f"{__name__}:most_uncertain")
    function = mine(model, incumbent(model, x[:6]))
    assert isinstance(function, MostUncertain)
    assert torch.allclose(evaluate_on(function, x), model.predict(x)[1], atol=1e-10)


def test_bad_names_and_factories(generator):
    with pytest.raises(ValueError, match="acquisition must be one of .*'epd'.* or an import path"):
        make_acquisition("thompson")
    with pytest.raises(ValueError, match="acquisition must be one of"):
        make_acquisition("all")  # a mode of the loop
    with pytest.raises(ValueError, match="cannot import 'no_such_module'"):
        make_acquisition("no_such_module:make")
    with pytest.raises(TypeError, match="must be callable as \\(model, best_f\\); got int"):
        make_acquisition(f"{__name__}:NOT_CALLABLE")
    model, x = fitted(generator)
    with pytest.raises(TypeError, match="returned a NoneType, not a BoTorch AcquisitionFunction"):
        make_acquisition(f"{__name__}:returns_nothing")(model, incumbent(model, x[:6]))

import math

import pytest
import torch
from botorch.models.model import Model
from gpytorch.kernels import MaternKernel, ScaleKernel

from rewardgp.models import RewardGP
from rewardgp.models.gp import EXHAUSTIVE_REFITS, RefitRule

D64 = torch.float64


def plain_se(a: torch.Tensor, b: torch.Tensor, signal2: float, lengthscale: float) -> torch.Tensor:
    """theta0^2 exp(-||a - b||^2 / (2 theta1^2)), written out with loops."""
    out = torch.empty(a.shape[0], b.shape[0], dtype=D64)
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i, j] = signal2 * math.exp(-float(((a[i] - b[j]) ** 2).sum()) / (2 * lengthscale**2))
    return out


def set_hyperparameters(model: RewardGP, *, lengthscale: float, outputscale: float, noise: float, mean: float) -> dict:
    """Set the hyperparameters; returns the values the model holds (GPyTorch's
    constraint transforms round the raw values, so the closed form reads them back)."""
    model.covar_module.base_kernel.lengthscale = lengthscale
    model.covar_module.outputscale = outputscale
    model.likelihood.noise = noise
    model.mean_module.constant = mean
    model.eval()
    return {
        "lengthscale": float(model.covar_module.base_kernel.lengthscale),
        "outputscale": float(model.covar_module.outputscale),
        "noise": float(model.likelihood.noise),
        "mean": float(model.mean_module.constant),
    }


def closed_form(x_train, y_train, x_test, *, lengthscale, outputscale, noise, mean):
    """Daniel et al. 2014: mu = m + k^T K^-1 (R - m), sigma^2 = k(o,o) - k^T K^-1 k, on
    normalised inputs and standardised ratings, mapped back to rating units."""
    lo, hi = x_train.min(0).values, x_train.max(0).values
    xn, tn = (x_train - lo) / (hi - lo), (x_test - lo) / (hi - lo)
    ym, ys = y_train.mean(), y_train.std()
    r = (y_train - ym) / ys
    K = plain_se(xn, xn, outputscale, lengthscale) + noise * torch.eye(len(xn), dtype=D64)
    k = plain_se(xn, tn, outputscale, lengthscale)
    alpha = torch.linalg.solve(K, r - mean)
    mu = mean + k.T @ alpha
    var = outputscale - (k * torch.linalg.solve(K, k)).sum(0)
    return ym + ys * mu, ys**2 * var


@pytest.fixture
def data(generator):
    x = 5 * torch.rand(25, 3, generator=generator, dtype=D64) - 2
    y = torch.sin(x).sum(-1) + 0.1 * torch.randn(25, generator=generator, dtype=D64)
    return x, y


def test_is_a_botorch_model(data):
    assert isinstance(RewardGP(*data), Model)


def test_posterior_equals_the_closed_form(data, generator):
    x, y = data
    hyper = {"lengthscale": 0.4, "outputscale": 1.7, "noise": 0.05, "mean": 0.3}
    model = RewardGP(x, y)
    hyper = set_hyperparameters(model, **hyper)
    test = 5 * torch.rand(7, 3, generator=generator, dtype=D64) - 2
    mean, std = model.predict(test)
    mu, var = closed_form(x, y, test, **hyper)
    assert torch.allclose(mean, mu, atol=1e-8, rtol=0)
    assert torch.allclose(std**2, var, atol=1e-8, rtol=0)
    assert float(model.noise_std) == pytest.approx(math.sqrt(hyper["noise"]) * float(y.std()), rel=1e-10)


def test_conditioning_on_a_new_rating_equals_the_closed_form(data, generator):
    x, y = data
    hyper = {"lengthscale": 0.4, "outputscale": 1.7, "noise": 0.05, "mean": 0.3}
    model = RewardGP(x, y)
    h = set_hyperparameters(model, **hyper)
    new_x = 5 * torch.rand(2, 3, generator=generator, dtype=D64) - 2
    new_y = torch.tensor([0.5, -1.0], dtype=D64)
    updated = model.add_ratings(new_x, new_y)
    assert model.outcomes.shape[0] == 25  # the original is unchanged
    assert updated.outcomes.shape[0] == 27
    test = 5 * torch.rand(5, 3, generator=generator, dtype=D64) - 2
    mean, std = updated.predict(test)
    # The same hyperparameters and the old scaling, on all 27 ratings.
    lo, hi = x.min(0).values, x.max(0).values
    ym, ys = y.mean(), y.std()
    xa, ya = torch.cat([x, new_x]), torch.cat([y, new_y])
    xn, tn = (xa - lo) / (hi - lo), (test - lo) / (hi - lo)
    K = plain_se(xn, xn, h["outputscale"], h["lengthscale"]) + h["noise"] * torch.eye(27, dtype=D64)
    k = plain_se(xn, tn, h["outputscale"], h["lengthscale"])
    mu = ym + ys * (h["mean"] + k.T @ torch.linalg.solve(K, (ya - ym) / ys - h["mean"]))
    var = ys**2 * (h["outputscale"] - (k * torch.linalg.solve(K, k)).sum(0))
    assert torch.allclose(mean, mu, atol=1e-8, rtol=0)
    assert torch.allclose(std**2, var, atol=1e-8, rtol=0)


def test_refit_on_request_moves_the_hyperparameters(data, generator):
    x, y = data
    model = RewardGP(x[:10], y[:10]).fit()
    before = model.hyperparameters()
    refitted = model.add_ratings(x[10:], y[10:], refit=True)
    after = refitted.hyperparameters()
    assert refitted.outcomes.shape[0] == 25
    assert not torch.allclose(before.lengthscale, after.lengthscale)
    # A refit model predicts its own training ratings better than the prior would.
    mean, _ = refitted.predict(x)
    assert float(((mean - y) ** 2).mean()) < 0.1 * float(y.var())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hyperparameter_recovery(seed):
    g = torch.Generator().manual_seed(seed)
    n, lengthscale, signal, noise = 200, 0.15, 2.0, 0.3
    x = torch.rand(n, 2, generator=g, dtype=D64)
    # The sample's covariance, vectorised (plain_se's loops took most of this test's time at n = 200).
    K = signal**2 * torch.exp(-(torch.cdist(x, x) ** 2) / (2 * lengthscale**2)) + 1e-9 * torch.eye(n, dtype=D64)
    f = torch.linalg.cholesky(K) @ torch.randn(n, generator=g, dtype=D64)
    y = f + noise * torch.randn(n, generator=g, dtype=D64)
    fitted = RewardGP(x, y).fit().hyperparameters()
    assert fitted.signal_std == pytest.approx(signal, rel=0.25)
    assert fitted.noise_std == pytest.approx(noise, rel=0.25)
    # Isotropic in normalised units: each raw lengthscale is that times the dimension's range.
    assert torch.allclose(fitted.lengthscale, torch.full((2,), lengthscale, dtype=D64), rtol=0.25)


def test_ard_option_and_any_gpytorch_kernel(data):
    x, y = data
    ard = RewardGP(x, y, ard=True).fit()
    assert ard.covar_module.base_kernel.lengthscale.shape[-1] == 3
    matern = RewardGP(x, y, covar_module=ScaleKernel(MaternKernel(nu=2.5))).fit()
    mean, std = matern.predict(x[:4])
    assert mean.shape == (4,) and (std > 0).all()
    assert float(((mean - y[:4]) ** 2).mean()) < float(y.var())


@pytest.mark.parametrize(
    ("outcomes", "ratings", "message"),
    [
        (
            torch.zeros(3, 2, dtype=D64),
            torch.tensor([0.0, math.nan, 1.0], dtype=D64),
            "ratings must be finite; got nan at index 1",
        ),
        (
            torch.zeros(3, 2, dtype=D64),
            torch.tensor([0.0, math.inf, 1.0], dtype=D64),
            "ratings must be finite; got inf",
        ),
        (torch.zeros(3, dtype=D64), torch.zeros(3, dtype=D64), "outcomes must have 2 dimensions; got shape \\(3,\\)"),
        (torch.zeros(0, 2, dtype=D64), torch.zeros(0, dtype=D64), "outcomes must not be empty"),
        (torch.zeros(3, 2, dtype=D64), torch.zeros(4, dtype=D64), "same length; got 3 and 4"),
        (torch.zeros(3, 2, dtype=D64), torch.zeros(3, dtype=torch.float32), "ratings must have the dtype of outcomes"),
        (torch.zeros(3, 2, dtype=D64), torch.zeros(3, 2, dtype=D64), "ratings must have shape"),
        (torch.full((3, 2), math.nan, dtype=D64), torch.zeros(3, dtype=D64), "outcomes must be finite"),
    ],
)
def test_bad_training_data_is_refused(outcomes, ratings, message):
    with pytest.raises(ValueError, match=message):
        RewardGP(outcomes, ratings)


def test_bad_new_ratings_change_nothing(data):
    x, y = data
    model = RewardGP(x, y).fit()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="outcomes must have 3 columns"):
        model.add_ratings(torch.zeros(1, 2, dtype=D64), torch.zeros(1, dtype=D64))
    with pytest.raises(ValueError, match="ratings must be finite"):
        model.add_ratings(torch.zeros(1, 3, dtype=D64), torch.tensor([math.nan], dtype=D64))
    with pytest.raises(ValueError, match="dtype of the model's training outcomes"):
        model.add_ratings(torch.zeros(1, 3), torch.zeros(1))
    with pytest.raises(ValueError, match="outcomes must have 3 columns"):
        model.predict(torch.zeros(2, 4, dtype=D64))
    assert model.outcomes.shape == (25, 3)
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[k]), k


def test_same_seed_same_fit(data):
    x, y = data
    a = RewardGP(x, y).fit().predict(x[:5])
    b = RewardGP(x, y).fit().predict(x[:5])
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def _cached_tensors(model):
    """The tensors of a conditioned model's prediction caches."""
    strategy = model.prediction_strategy
    found = [v for v in vars(strategy).values() if torch.is_tensor(v)]
    for value in getattr(strategy, "_memoize_cache", {}).values():
        found += [v for v in (value if isinstance(value, tuple) else (value,)) if torch.is_tensor(v)]
    return found


def test_chained_conditioning_holds_no_autograd_graph(data, generator):
    # A loop that conditions on new ratings every iteration must not chain the caches of every
    # earlier model through autograd (the `all` baseline grew to 12 GB at 4,000 ratings).
    x, y = data
    model = RewardGP(x, y).fit()
    for _ in range(3):
        new_x = 5 * torch.rand(4, 3, generator=generator, dtype=D64) - 2
        model = model.add_ratings(new_x, torch.sin(new_x).sum(-1))
        model.predict(new_x)
    cached = _cached_tensors(model)
    assert cached and not any(t.requires_grad for t in cached)


# ------------------------------------------------------------------ refits (issue 16)


def plain_log_marginal_likelihood(x, y, log_lengthscale, log_outputscale, log_noise, mean):
    """The per-rating exact log marginal likelihood of the scaled SE on normalised inputs and
    standardised ratings, written out: -(r^T K^-1 r + log|K| + n log 2 pi) / (2 n)."""
    lo, hi = x.min(0).values, x.max(0).values
    xn = (x - lo) / (hi - lo)
    r = (y - y.mean()) / y.std() - mean
    d2 = ((xn[:, None, :] - xn[None, :, :]) ** 2).sum(-1)
    K = log_outputscale.exp() * torch.exp(-d2 / (2 * log_lengthscale.exp() ** 2))
    K = K + log_noise.exp() * torch.eye(len(y), dtype=D64)
    L = torch.linalg.cholesky(K)
    alpha = torch.cholesky_solve(r.unsqueeze(-1), L).squeeze(-1)
    n = len(y)
    return -(r @ alpha + 2 * L.diagonal().log().sum() + n * math.log(2 * math.pi)) / (2 * n)


def plain_value_and_gradient(model, x, y):
    """The plain log marginal likelihood at ``model``'s hyperparameters and its gradient in
    (log lengthscale, log outputscale, log noise, mean)."""
    params = [
        torch.tensor(math.log(model.covar_module.base_kernel.lengthscale.item()), dtype=D64, requires_grad=True),
        torch.tensor(math.log(float(model.covar_module.outputscale)), dtype=D64, requires_grad=True),
        torch.tensor(math.log(float(model.likelihood.noise)), dtype=D64, requires_grad=True),
        torch.tensor(float(model.mean_module.constant), dtype=D64, requires_grad=True),
    ]
    value = plain_log_marginal_likelihood(x, y, *params)
    return float(value), torch.stack(torch.autograd.grad(value, params))


WARM_ONLY = RefitRule(fresh_up_to=0, fresh_at_powers_of_two=False)


def test_a_warm_refit_reaches_the_cold_fits_optimum(data):
    # ML-II without priors: the optimum is where the written-out likelihood's gradient vanishes.
    x, y = data
    cold = RewardGP(x, y, priors=False).fit()
    warm = RewardGP(x[:12], y[:12], priors=False).fit().refit(x, y, rule=WARM_ONLY)
    for model in (cold, warm):
        value, grad = plain_value_and_gradient(model, x, y)
        assert value == pytest.approx(model.log_marginal_likelihood(), abs=1e-8)
        assert float(grad.abs().max()) < 1e-3
    a, b = cold.hyperparameters(), warm.hyperparameters()
    assert b.signal_std == pytest.approx(a.signal_std, rel=1e-3)
    assert b.noise_std == pytest.approx(a.noise_std, rel=1e-3)
    assert torch.allclose(b.lengthscale, a.lengthscale, rtol=1e-3)


def test_fresh_starts_follow_the_schedule():
    rule = RefitRule()  # up to 8 ratings, then where the count reaches a power of two
    assert all(rule.fresh_start_due(n - 1, n) for n in range(2, 9))
    assert rule.fresh_start_due(15, 16) and rule.fresh_start_due(30, 33) and rule.fresh_start_due(40, 200)
    assert not any(rule.fresh_start_due(n - 1, n) for n in (9, 10, 15, 17, 31, 33, 63))
    assert not rule.fresh_start_due(16, 16)  # the same data again
    assert all(EXHAUSTIVE_REFITS.fresh_start_due(n - 1, n) for n in (9, 17, 100, 1000))


def count_fits(monkeypatch):
    calls = []
    fit = RewardGP.fit

    def counted(self, **kwargs):
        calls.append(self.ratings.numel())
        return fit(self, **kwargs)

    monkeypatch.setattr(RewardGP, "fit", counted)
    return calls


def test_refit_starts_fresh_where_due_and_warm_otherwise(data, monkeypatch):
    x, y = data
    model = RewardGP(x[:15], y[:15]).fit()
    calls = count_fits(monkeypatch)
    at_16 = model.refit(x[:16], y[:16])  # 16 is a power of two: warm and fresh
    assert calls == [16, 16]
    at_16.refit(x[:17], y[:17])  # warm only
    assert calls == [16, 16, 17]
    model.refit(x[:16], y[:16], rule=EXHAUSTIVE_REFITS)
    assert calls == [16, 16, 17, 16, 16]


def test_the_skip_rule_skips_only_an_unchanged_optimum_and_refits_when_ratings_move_it(data, monkeypatch):
    x, y = data
    rule = RefitRule(fresh_up_to=0, fresh_at_powers_of_two=False, skip_below=1e-6)
    fitted = RewardGP(x[:17], y[:17], priors=False).fit()
    assert 17 * fitted.fit_gradient() ** 2 < 1e-6  # a fitted model is stationary
    calls = count_fits(monkeypatch)
    same = fitted.refit(x[:17], y[:17], rule=rule)  # nothing changed: no fit
    assert calls == []
    assert same is not fitted and same.predict(x[:3])[0].equal(fitted.predict(x[:3])[0])
    # Eight more ratings, from the other half of the data: the optimum moves, so it is fitted.
    moved = fitted.refit(x, y, rule=rule)
    assert calls == [25]
    _, grad = plain_value_and_gradient(moved, x, y)
    assert float(grad.abs().max()) < 1e-3
    assert not torch.allclose(moved.hyperparameters().lengthscale, fitted.hyperparameters().lengthscale, rtol=1e-3)
    # Other ratings of the same outcomes: the optimum moves again, and it is fitted again.
    scaled = fitted.refit(x[:17], 2 * y[:17] + torch.sin(3 * x[:17, 0]), rule=rule)
    assert calls == [25, 17]
    assert scaled.fit_gradient() < 1e-3


def test_a_refit_model_is_rebuilt_exactly_from_its_state(data):
    # What a resumed run does: the model is (ratings, hyperparameters), whichever way refit went.
    x, y = data
    model = RewardGP(x[:15], y[:15]).fit()
    skip_all = RefitRule(fresh_up_to=0, fresh_at_powers_of_two=False, skip_below=math.inf)
    test = x[:4] + 0.1
    for refitted in (model.refit(x[:16], y[:16]), model.refit(x[:16], y[:16], rule=skip_all)):
        rebuilt = refitted.new_like(x[:16], y[:16])
        rebuilt.load_state_dict(refitted.state_dict())
        rebuilt.eval()
        for a, b in zip(refitted.predict(test), rebuilt.predict(test), strict=True):
            assert torch.equal(a, b)

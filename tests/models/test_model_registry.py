"""Reward models by name: the registry's factories, their specs and their kernels."""

import math

import pytest
import torch
from gpytorch.kernels import MaternKernel, ScaleKernel

from rewardgp.models import MODELS, DeepKernelRewardGP, ModelSpec, RewardGP, build_model

D64 = torch.float64


def toy_data(n=20, d=3, seed=0, dtype=D64):
    g = torch.Generator().manual_seed(seed)
    x = 4 * torch.rand(n, d, generator=g, dtype=dtype) - 1
    y = torch.sin(2 * x[:, 0]) - x[:, 1] ** 2 + 0.05 * torch.randn(n, generator=g, dtype=dtype)
    return x, y


def not_a_model(outcomes, ratings):
    return torch.nn.Linear(2, 1)


def test_the_built_ins_are_registered():
    assert {"gp", "matern", "deep_kernel"} <= set(MODELS.names())


def test_build_model_records_the_spec_with_plain_kwargs():
    x, y = toy_data()
    model = build_model("deep_kernel", x, y, hidden=(8, 4), feature_dim=3, seed=2)
    assert isinstance(model, DeepKernelRewardGP)
    assert model.spec == ModelSpec("deep_kernel", {"hidden": [8, 4], "feature_dim": 3, "seed": 2})
    assert [m.out_features for m in model.feature_extractor if isinstance(m, torch.nn.Linear)] == [8, 4, 3]


def test_gp_by_name_is_the_default_reward_gp():
    x, y = toy_data()
    named, direct = build_model("gp", x, y, ard=True).fit(), RewardGP(x, y, ard=True).fit()
    assert type(named) is RewardGP
    for (ka, va), (kb, vb) in zip(named.state_dict().items(), direct.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)


@pytest.mark.parametrize("nu", [0.5, 1.5, 2.5])
def test_matern_by_name_is_the_matern_covariance(nu):
    x, y = toy_data()
    model = build_model("matern", x, y, nu=nu, ard=True)
    base = model.covar_module.base_kernel
    assert isinstance(model.covar_module, ScaleKernel) and isinstance(base, MaternKernel) and base.nu == nu
    base.lengthscale = torch.tensor([0.3, 0.7, 1.1], dtype=D64)
    model.covar_module.outputscale = 1.9
    xn = model.input_transform(x)
    with torch.no_grad():
        K = model.covar_module(xn).to_dense()
    r = (((xn[:, None, :] - xn[None, :, :]) / torch.tensor([0.3, 0.7, 1.1], dtype=D64)) ** 2).sum(-1).sqrt()
    shape = {
        0.5: torch.exp(-r),
        1.5: (1 + math.sqrt(3) * r) * torch.exp(-math.sqrt(3) * r),
        2.5: (1 + math.sqrt(5) * r + 5 * r**2 / 3) * torch.exp(-math.sqrt(5) * r),
    }[nu]
    assert torch.allclose(K, float(model.covar_module.outputscale) * shape, atol=1e-10, rtol=0)


def test_matern_has_the_squared_exponentials_priors_constraints_and_start():
    x, y = toy_data()
    matern, se = build_model("matern", x, y), build_model("gp", x, y)
    m, s = matern.covar_module.base_kernel, se.covar_module.base_kernel
    assert torch.equal(m.lengthscale, s.lengthscale)
    assert torch.equal(matern.covar_module.outputscale, se.covar_module.outputscale)
    assert m.raw_lengthscale_constraint.lower_bound == s.raw_lengthscale_constraint.lower_bound
    assert m.lengthscale_prior.loc == s.lengthscale_prior.loc and m.lengthscale_prior.scale == s.lengthscale_prior.scale
    assert float(matern.likelihood.noise) == float(se.likelihood.noise)
    assert not hasattr(build_model("matern", x, y, priors=False).covar_module.base_kernel, "lengthscale_prior")


def test_a_model_built_from_its_default_parts_has_a_spec_and_one_given_modules_has_none():
    x, y = toy_data()
    assert RewardGP(x, y, ard=True).spec == ModelSpec(
        "gp", {"ard": True, "priors": True, "noise_lower": 1e-6, "normalize_inputs": True}
    )
    assert RewardGP(x, y, covar_module=ScaleKernel(MaternKernel())).spec is None
    assert DeepKernelRewardGP(x, y).spec.name == "deep_kernel"
    assert DeepKernelRewardGP(x, y, feature_extractor=torch.nn.Linear(3, 2, dtype=D64)).spec is None

    class MyGP(RewardGP):
        pass

    assert MyGP(x, y).spec is None  # "gp" would rebuild a RewardGP, not a MyGP


def test_the_spec_survives_refit_conditioning_and_new_data():
    x, y = toy_data(n=25)
    model = build_model("matern", x[:20], y[:20], nu=1.5).fit()
    spec = model.spec
    assert model.refit(x, y).spec == spec
    assert model.add_ratings(x[20:], y[20:]).spec == spec
    assert model.add_ratings(x[20:], y[20:], refit=True).spec == spec
    assert model.with_data(x, y).spec == spec
    fresh = model.new_like(x, y)
    assert fresh.spec == spec and isinstance(fresh.covar_module.base_kernel, MaternKernel)
    # a model built by name starts afresh from its factory; the fitted one has moved away
    assert torch.equal(
        fresh.covar_module.base_kernel.lengthscale, build_model("matern", x, y).covar_module.base_kernel.lengthscale
    )
    assert not torch.equal(fresh.covar_module.base_kernel.lengthscale, model.covar_module.base_kernel.lengthscale)


def test_a_deep_kernel_starts_its_new_models_from_its_network():
    x, y = toy_data()
    model = build_model("deep_kernel", x, y, hidden=[8]).fit(steps=20)
    new = model.new_like(*toy_data(seed=1))
    for a, b in zip(model.feature_extractor.parameters(), new.feature_extractor.parameters(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(model.covar_module.base_kernel.lengthscale, new.covar_module.base_kernel.lengthscale)


def test_the_deep_kernel_factory_is_seeded_and_leaves_the_global_generator_alone():
    x, y = toy_data()
    state = torch.get_rng_state()
    a, b = build_model("deep_kernel", x, y, seed=3), build_model("deep_kernel", x, y, seed=3)
    c = build_model("deep_kernel", x, y, seed=4)
    assert torch.equal(torch.get_rng_state(), state)
    first = next(a.feature_extractor.parameters())
    assert torch.equal(first, next(b.feature_extractor.parameters()))
    assert not torch.equal(first, next(c.feature_extractor.parameters()))


def test_float32_outcomes_give_a_float32_model():
    x, y = toy_data(dtype=torch.float32)
    for name in ("gp", "matern", "deep_kernel"):
        model = build_model(name, x, y)
        assert all(p.dtype == torch.float32 for p in model.parameters()), name


@pytest.mark.parametrize(
    ("name", "kwargs", "message"),
    [
        ("gaussian", {}, r"reward model must be one of \('gp', 'matern', 'deep_kernel'"),
        ("gp", {"lengthscale": 0.3}, r"reward model 'gp' does not take \{'lengthscale': 0.3\}"),
        ("matern", {"nu": 2.0}, r"nu must be one of \(0.5, 1.5, 2.5\); got 2.0"),
        ("gp", {"ard": torch.tensor(True)}, r"reward model 'gp': ard must be a plain value .* got a Tensor"),
        (
            "matern",
            {"kernel": MaternKernel()},
            r"reward model 'matern': kernel must be a plain value .* got a MaternKernel",
        ),
        ("gp", {"outcomes": 1}, "reward model 'gp': outcomes are the data, not a keyword argument"),
        (f"{__name__}:not_a_model", {}, "must return a RewardGP; its factory returned a Linear"),
    ],
)
def test_bad_names_and_arguments_are_refused(name, kwargs, message):
    x, y = toy_data()
    with pytest.raises(ValueError, match=message):
        build_model(name, x, y, **kwargs)

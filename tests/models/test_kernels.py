"""GPIRL's kernel module (Levine et al. 2011, eq. 5) and its hyperprior against plain formulas,
its gradients by gradcheck, and its errors; the squared-exponential factory's shape."""

import math

import pytest
import torch
from gpytorch.kernels import MaternKernel, RBFKernel, ScaleKernel

from rewardgp.models.kernels import GPIRLKernel, squared_exponential

LAM = [0.5, 2.0, 0.1]
BETA, NOISE, ARD = 3.0, 0.05, 0.3


def kernels():
    """The same ``lambda``, ``beta`` under both parameterisations: GPIRL's ``exp`` transforms and
    the factory's softplus with a lower bound (the GP reward of continuous IOC)."""
    gpirl = GPIRLKernel(3, noise=NOISE, ard_weight=ARD).double()
    se = squared_exponential(3, ard=True).double()
    ioc = GPIRLKernel(3, squared_exponential=se, noise=NOISE, ard_weight=ARD).double()
    for kernel in (gpirl, ioc):
        s = kernel.squared_exponential
        s.base_kernel.lengthscale = torch.tensor(LAM, dtype=torch.float64) ** -0.5
        s.outputscale = torch.tensor(BETA, dtype=torch.float64)
    return {"exp": gpirl, "softplus": ioc}


def plain_k(a, b):
    return BETA * math.exp(-0.5 * sum(l * (float(x) - float(y)) ** 2 for l, x, y in zip(LAM, a, b, strict=True)))


@pytest.mark.parametrize("name", ["exp", "softplus"])
def test_covariances_match_the_plain_formula(name, generator):
    kernel = kernels()[name]
    x = torch.randn(4, 3, generator=generator, dtype=torch.float64)
    y = torch.randn(5, 3, generator=generator, dtype=torch.float64)
    damp = math.exp(-0.5 * NOISE * sum(LAM))
    with torch.no_grad():
        assert float(kernel.damping()) == pytest.approx(damp, rel=1e-13)
        torch.testing.assert_close(kernel.inverse_widths(), torch.tensor(LAM, dtype=torch.float64))
        k_xy, k_uu, k_ru = kernel.covariance(x, y), kernel.inducing_covariance(x), kernel.cross_covariance(x, y)
        as_gpytorch = kernel(x, y).to_dense()  # the module as a GPyTorch kernel: the squared exponential
    for i in range(4):
        for j in range(5):
            assert float(k_xy[i, j]) == pytest.approx(plain_k(x[i], y[j]), rel=1e-12)
            assert float(k_ru[i, j]) == pytest.approx(damp * plain_k(x[i], y[j]), rel=1e-12)
        for j in range(4):
            expected = plain_k(x[i], x[j]) * (1.0 if i == j else damp)
            assert float(k_uu[i, j]) == pytest.approx(expected, rel=1e-12)
    torch.testing.assert_close(as_gpytorch, k_xy)


@pytest.mark.parametrize("name", ["exp", "softplus"])
def test_log_prior_matches_the_plain_formula(name, generator):
    kernel = kernels()[name]
    x = torch.randn(4, 3, generator=generator, dtype=torch.float64)
    with torch.no_grad():
        k_inv = torch.linalg.inv(kernel.inducing_covariance(x))
        value = float(kernel.log_prior(k_inv))
    frobenius = sum(float(k_inv[i, j]) ** 2 for i in range(4) for j in range(4))
    assert value == pytest.approx(-0.5 * frobenius - sum(math.log(ARD * l + 1.0) for l in LAM), rel=1e-12)


def test_given_raw_values_replace_the_modules_own():
    kernel = kernels()["exp"]
    log_lam = torch.tensor(LAM, dtype=torch.float64).log()
    raw = GPIRLKernel.raw_from_logs(log_lam + 1.0, torch.tensor(math.log(BETA) - 1.0, dtype=torch.float64))
    lengthscale, outputscale = kernel.hyperparameters(raw)
    torch.testing.assert_close(lengthscale**-2, torch.tensor(LAM, dtype=torch.float64) * math.e)
    assert float(outputscale) == pytest.approx(BETA / math.e, rel=1e-13)
    assert float(kernel.hyperparameters()[1].detach()) == pytest.approx(BETA, rel=1e-13)  # the module's own


@pytest.mark.parametrize("name", ["exp", "softplus"])
def test_gradcheck_of_matrices_and_prior_in_the_raw_values(name, generator):
    kernel = kernels()[name]
    x = torch.randn(4, 3, generator=generator, dtype=torch.float64)
    y = torch.randn(3, 3, generator=generator, dtype=torch.float64)
    w_uu = torch.randn(4, 4, generator=generator, dtype=torch.float64)
    w_ru = torch.randn(4, 3, generator=generator, dtype=torch.float64)
    se = kernel.squared_exponential

    def objective(raw_lengthscale, raw_outputscale):
        raw = {"raw_lengthscale": raw_lengthscale, "raw_outputscale": raw_outputscale}
        k_uu = kernel.inducing_covariance(x, raw)
        value = (w_uu * k_uu).sum() + (w_ru * kernel.cross_covariance(x, y, raw)).sum()
        return value + kernel.log_prior(torch.linalg.inv(k_uu), raw)

    args = (
        se.base_kernel.raw_lengthscale.detach().clone().requires_grad_(True),
        se.raw_outputscale.detach().clone().requires_grad_(True),
    )
    assert torch.autograd.gradcheck(objective, args)


def test_bad_kernels_raise_clear_errors():
    with pytest.raises(ValueError, match=r"ScaleKernel over an RBFKernel; got ScaleKernel\(MaternKernel\)"):
        GPIRLKernel(2, squared_exponential=ScaleKernel(MaternKernel(ard_num_dims=2)))
    with pytest.raises(ValueError, match=r"one lengthscale per input \(ard_num_dims=2\); got ard_num_dims=None"):
        GPIRLKernel(2, squared_exponential=ScaleKernel(RBFKernel()))
    with pytest.raises(ValueError, match="noise must be >= 0"):
        GPIRLKernel(2, noise=-1.0)

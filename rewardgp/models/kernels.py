"""The kernels of the papers, built from GPyTorch's modules.

One factory serves the rating GP (Daniel et al. 2014), GPIRL (Levine et al. 2011) and the
GP rewards of continuous IOC (Levine and Koltun 2012): all use a scaled squared
exponential, isotropic or with one lengthscale per input (ARD).
"""

from __future__ import annotations

import math

import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.priors import LogNormalPrior


def squared_exponential(
    dim: int,
    *,
    ard: bool = False,
    batch_shape: torch.Size = torch.Size(),  # noqa: B008
    lengthscale: float = 0.5,
    lengthscale_lower: float = 1e-3,
    outputscale_lower: float = 1e-6,
    lengthscale_prior: bool = False,
) -> ScaleKernel:
    """The scaled squared-exponential kernel ``theta0^2 exp(-||o - o'||^2 / (2 theta1^2))``.

    Daniel et al. 2014, eq. 2; with ``ard=True`` one lengthscale per input, which is
    Levine et al. 2011's ``beta exp(-1/2 (x - x')^T Lambda (x - x'))`` with
    ``Lambda = diag(lengthscale^-2)`` and ``beta = outputscale``.

    By default no priors: the papers fit these hyperparameters by maximum likelihood.
    ``lengthscale_prior=True`` registers BoTorch's dimension-scaled log-normal prior
    (Hvarfner et al. 2024), ``LogNormal(sqrt(2) + log(d)/2, sqrt(3))`` on each lengthscale.

    Args:
        dim: The input dimension ``d``.
        ard: One lengthscale per input dimension instead of a shared one.
        batch_shape: For a batch of independent kernels.
        lengthscale: The initial lengthscale, in the kernel's input units (normalised
            ones, the unit cube, inside :class:`~rewardgp.models.RewardGP`).
        lengthscale_lower: Lower bound on each lengthscale.
        lengthscale_prior: Register the dimension-scaled log-normal prior.
        outputscale_lower: Lower bound on ``theta0^2`` (initially 1: ratings are standardised).
    """
    if dim < 1:
        raise ValueError(f"dim must be >= 1; got {dim}")
    if lengthscale <= lengthscale_lower:
        raise ValueError(f"lengthscale must exceed lengthscale_lower {lengthscale_lower}; got {lengthscale}")
    prior = LogNormalPrior(loc=math.sqrt(2) + 0.5 * math.log(dim), scale=math.sqrt(3)) if lengthscale_prior else None
    base = RBFKernel(
        ard_num_dims=dim if ard else None,
        batch_shape=batch_shape,
        lengthscale_constraint=GreaterThan(lengthscale_lower),
        lengthscale_prior=prior,
    )
    base.lengthscale = torch.full_like(base.lengthscale, lengthscale)
    kernel = ScaleKernel(base, batch_shape=batch_shape, outputscale_constraint=GreaterThan(outputscale_lower))
    kernel.outputscale = torch.ones_like(kernel.outputscale)
    return kernel

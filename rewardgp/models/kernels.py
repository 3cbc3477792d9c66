"""The kernels of the papers, built from GPyTorch's modules.

One factory, :func:`squared_exponential`, serves the rating GP (Daniel et al. 2014) and the GP
reward of continuous IOC (Levine and Koltun 2012): a scaled squared exponential, isotropic or
with one lengthscale per input (ARD). One module, :class:`GPIRLKernel`, is GPIRL's kernel and
its hyperprior (Levine et al. 2011), shared by GPIRL and the GP reward of continuous IOC.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import gpytorch
import torch
from gpytorch.constraints import GreaterThan, Positive
from gpytorch.kernels import Kernel, RBFKernel, ScaleKernel
from gpytorch.priors import LogNormalPrior
from torch import Tensor
from torch.func import functional_call

#: ``lambda_i <= 1e100`` (and ``>= 1e-100``) in :meth:`GPIRLKernel.matrices`, as ``gpirlkernel.m``.
LOG_MAX_INVERSE_WIDTH = math.log(1e100)
#: ``|log beta| <= 300`` in :meth:`GPIRLKernel.matrices`.
LOG_MAX_SIGNAL = 300.0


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


class GPIRLKernel(Kernel):
    """GPIRL's kernel and its hyperprior (Levine et al. 2011, Sec. 4, eqs. 4 and 5).

    An ARD squared exponential whose covariance between distinct points is damped by the small
    fixed noise term ``noise = 2 sigma^2``::

        k(x_i, x_j) = beta exp(-1/2 (x_i - x_j)^T Lambda (x_i - x_j) - 1[i != j] sigma^2 tr(Lambda)),

    ``Lambda = diag(lambda)`` with the ARD weights ``lambda = lengthscale^-2`` and ``beta`` the
    outputscale, so ``K_uu = beta exp(-D/2) * (c + (1 - c) I)`` elementwise, with squared distances
    ``D_ij = (x_i - x_j)^T Lambda (x_i - x_j)`` and ``c = exp(-1/2 noise sum_i lambda_i)`` (``gpirlkernel.m``). The hyperprior is the penalty against high partial correlation between
    inducing points and the sparsity prior on the ARD weights (``gpirlopt.m``)::

        log p(theta) = -1/2 ||K_uu^-1||_F^2 - sum_i log(ard_weight lambda_i + 1).

    The squared exponential is GPyTorch's ``ScaleKernel(RBFKernel(ard_num_dims=d))``, its positive
    quantities stored raw with registered constraints; by default both are ``exp`` transforms,
    ``raw_lengthscale = -1/2 log lambda`` and ``raw_outputscale = log beta``, the reference's
    ``exp`` xforms. :meth:`forward` is that squared exponential (undamped), as a GPyTorch kernel;
    the other methods give GPIRL's matrices and prior. Each takes ``raw``, the raw values by name
    (``raw_lengthscale``, ``1 x d``; ``raw_outputscale``, a scalar), so that an optimiser can own
    them; a missing name falls back to the module's own parameter.
    """

    def __init__(
        self,
        dim: int,
        *,
        squared_exponential: ScaleKernel | None = None,
        noise: float = 1e-2,
        ard_weight: float = 1.0,
    ) -> None:
        """GPIRL's kernel on ``d`` inputs.

        Args:
            dim: The input dimension ``d``.
            squared_exponential: A ``ScaleKernel`` over an ``RBFKernel`` with ``d`` ARD lengthscales;
                by default one with ``exp`` constraints and ``lambda = beta = 1``.
            noise: ``2 sigma^2``.
            ard_weight: The weight inside the sparsity prior (1 in GPIRL).
        """
        super().__init__()
        if squared_exponential is None:
            exp = Positive(transform=torch.exp, inv_transform=torch.log)
            squared_exponential = ScaleKernel(
                RBFKernel(ard_num_dims=dim, lengthscale_constraint=exp),
                outputscale_constraint=Positive(transform=torch.exp, inv_transform=torch.log),
            )
        se = squared_exponential
        if not (isinstance(se, ScaleKernel) and isinstance(se.base_kernel, RBFKernel)):
            name = type(se).__name__ + (f"({type(se.base_kernel).__name__})" if isinstance(se, ScaleKernel) else "")
            raise ValueError(f"squared_exponential must be a ScaleKernel over an RBFKernel; got {name}")
        if squared_exponential.base_kernel.ard_num_dims != dim:
            raise ValueError(
                f"squared_exponential must have one lengthscale per input (ard_num_dims={dim}); "
                f"got ard_num_dims={squared_exponential.base_kernel.ard_num_dims}"
            )
        if not noise >= 0 or not ard_weight > 0:
            raise ValueError(f"noise must be >= 0 and ard_weight > 0; got {noise} and {ard_weight}")
        self.squared_exponential = squared_exponential
        self.noise = noise
        self.ard_weight = ard_weight

    def _raw(self, raw: Mapping[str, Tensor] | None) -> dict[str, Tensor]:
        se = self.squared_exponential
        raw = raw or {}
        return {
            "base_kernel.raw_lengthscale": raw.get("raw_lengthscale", se.base_kernel.raw_lengthscale),
            "raw_outputscale": raw.get("raw_outputscale", se.raw_outputscale),
        }

    def hyperparameters(self, raw: Mapping[str, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """``(lengthscale d, outputscale)`` through the constraints."""
        se, values = self.squared_exponential, self._raw(raw)
        lengthscale = se.base_kernel.raw_lengthscale_constraint.transform(values["base_kernel.raw_lengthscale"])
        return lengthscale.reshape(-1), se.raw_outputscale_constraint.transform(values["raw_outputscale"])

    def inverse_widths(self, raw: Mapping[str, Tensor] | None = None) -> Tensor:
        """The ARD weights ``lambda = lengthscale^-2``, ``d``."""
        lengthscale, _ = self.hyperparameters(raw)
        return lengthscale**-2

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params: object) -> Tensor:
        """``beta exp(-1/2 (x1 - x2)^T Lambda (x1 - x2))``: ``n1 x d``, ``n2 x d`` -> ``n1 x n2``."""
        return self.squared_exponential.forward(x1, x2, diag=diag, **params)

    def covariance(self, x1: Tensor, x2: Tensor, raw: Mapping[str, Tensor] | None = None) -> Tensor:
        """:meth:`forward` at ``raw`` (undamped): ``n1 x d``, ``n2 x d`` -> ``n1 x n2``."""
        with gpytorch.settings.lazily_evaluate_kernels(False):
            k = functional_call(self.squared_exponential, self._raw(raw), (x1, x2))
        return k.to_dense()

    def damping(self, raw: Mapping[str, Tensor] | None = None) -> Tensor:
        """``c = exp(-1/2 noise sum_i lambda_i)``, the factor on the covariance of distinct points."""
        return self._damping(raw, self.noise)

    def inducing_covariance(self, x: Tensor, raw: Mapping[str, Tensor] | None = None) -> Tensor:
        """``K_uu`` of ``m x d`` points with the damping off the diagonal (eq. 5), ``m x m``."""
        return self._damped(self.covariance(x, x, raw), self.damping(raw))

    def cross_covariance(self, x1: Tensor, x2: Tensor, raw: Mapping[str, Tensor] | None = None) -> Tensor:
        """``c k(x1, x2)`` between distinct points (eq. 5, every pair damped): ``n1 x n2``."""
        return self.damping(raw) * self.covariance(x1, x2, raw)

    def log_prior(self, k_inv: Tensor, raw: Mapping[str, Tensor] | None = None) -> Tensor:
        """``-1/2 ||K_uu^-1||_F^2 - sum_i log(ard_weight lambda_i + 1)``, a scalar.

        Args:
            k_inv: ``m x m``, the inverse of :meth:`inducing_covariance` (the caller has it).
            raw: The raw hyperparameters.
        """
        return -0.5 * (k_inv * k_inv).sum() - torch.log1p(self.ard_weight * self.inverse_widths(raw)).sum()

    @staticmethod
    def raw_from_logs(log_inverse_widths: Tensor, log_signal: Tensor) -> dict[str, Tensor]:
        """The raw values at GPIRL's parameters ``log lambda`` (``d``) and ``log beta`` (a scalar),
        for the default ``exp`` constraints.

        As ``gpirlkernel.m``, ``lambda <= 1e100`` against overflow; and ``lambda >= 1e-100``, where
        the reference's ``exp(log lambda)`` underflows harmlessly to 0 but the lengthscale
        ``lambda^-1/2`` would overflow to inf (and its gradient to nan). Either bound is far
        outside any useful value: ``lambda d^2 <= 1e-100 d^2`` is no signal. ``beta`` is kept
        finite likewise, so that a line search's wild trial point gives a finite, if poor, objective.
        """
        log_inverse_widths = log_inverse_widths.clamp(-LOG_MAX_INVERSE_WIDTH, LOG_MAX_INVERSE_WIDTH)
        return {
            "raw_lengthscale": (-0.5 * log_inverse_widths).view(1, -1),
            "raw_outputscale": log_signal.clamp(-LOG_MAX_SIGNAL, LOG_MAX_SIGNAL),
        }

    def matrices(
        self,
        inducing: Tensor,
        states: Tensor,
        *,
        log_inverse_widths: Tensor,
        log_signal: Tensor,
        noise: float | None = None,
    ) -> tuple[Tensor, Tensor]:
        """``K_uu`` (``m x m``) and ``K_uf = c k(X_u, X_f)`` (``m x S``) at GPIRL's parameters
        (:meth:`raw_from_logs`, ``gpirlkernel.m``); ``noise`` overrides the module's."""
        raw = self.raw_from_logs(log_inverse_widths, log_signal)
        damping = self._damping(raw, self.noise if noise is None else noise)
        k_uu = self._damped(self.covariance(inducing, inducing, raw), damping)
        return k_uu, damping * self.covariance(inducing, states, raw)

    def _damping(self, raw: Mapping[str, Tensor] | None, noise: float) -> Tensor:
        return torch.exp(-0.5 * noise * self.inverse_widths(raw).sum())

    @staticmethod
    def _damped(k: Tensor, damping: Tensor) -> Tensor:
        eye = torch.eye(k.shape[-1], dtype=k.dtype, device=k.device)
        return k * (damping + (1.0 - damping) * eye)

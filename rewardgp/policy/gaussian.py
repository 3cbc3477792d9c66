"""The upper-level policy of episodic contextual policy search: pi(omega | s) = N(W phi(s), Sigma).

omega are the movement-primitive parameters (``p``), phi(s) the context features (``k``,
a constant first). MushroomRL's contract: policy search methods differ only in how they
weight samples; :meth:`LinearGaussianPolicy.fit` is the weighted maximum-likelihood step
they share.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite


@dataclass(frozen=True)
class LinearGaussianPolicy:
    """pi(omega | s) = N(W phi(s), Sigma).

    Attributes:
        weights: ``W``, ``p x k``.
        covariance: ``Sigma``, ``p x p``, symmetric positive definite.
    """

    weights: Tensor
    covariance: Tensor

    def __post_init__(self) -> None:
        if self.weights.dim() != 2:
            raise ValueError(f"weights must be p x k; got shape {tuple(self.weights.shape)}")
        p = self.weights.shape[0]
        if self.covariance.shape != (p, p):
            raise ValueError(f"covariance must be {p} x {p} like weights' rows; got {tuple(self.covariance.shape)}")
        if self.covariance.dtype != self.weights.dtype or self.covariance.device != self.weights.device:
            raise ValueError("weights and covariance must share dtype and device")

    @property
    def parameter_dim(self) -> int:
        """``p``."""
        return self.weights.shape[0]

    @property
    def feature_dim(self) -> int:
        """``k``."""
        return self.weights.shape[1]

    def _check_features(self, features: Tensor) -> Tensor:
        features = as_tensor("features", features, ndim=2)
        if features.shape[1] != self.feature_dim:
            raise ValueError(f"features must have {self.feature_dim} columns; got shape {tuple(features.shape)}")
        return features.to(self.weights)

    def mean(self, features: Tensor) -> Tensor:
        """``W phi(s)`` for ``n x k`` features; returns ``n x p``."""
        return self._check_features(features) @ self.weights.T

    def cholesky(self) -> Tensor:
        """The lower Cholesky factor of Sigma, ``p x p``."""
        return torch.linalg.cholesky(self.covariance)

    def sample(self, features: Tensor, *, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``omega ~ pi(. | s)`` for each of ``n x k`` features; returns ``n x p``.

        The noise is drawn on the CPU from ``generator`` and moved, so a seed gives the
        same samples on every device.
        """
        mean = self.mean(features)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype).to(mean.device)
        return mean + eps @ self.cholesky().T

    def log_prob(self, features: Tensor, parameters: Tensor) -> Tensor:
        """``log pi(omega_i | s_i)`` for ``n x k`` features and ``n x p`` parameters; returns ``n``."""
        diff = parameters - self.mean(features)
        L = self.cholesky()
        z = torch.linalg.solve_triangular(L, diff.T, upper=False)
        logdet = 2 * torch.log(torch.diagonal(L)).sum()
        return -0.5 * (z**2).sum(0) - 0.5 * logdet - 0.5 * self.parameter_dim * math.log(2 * math.pi)

    def entropy(self) -> Tensor:
        """The differential entropy of N(., Sigma) (the same for every context)."""
        logdet = torch.linalg.slogdet(self.covariance).logabsdet
        return 0.5 * logdet + 0.5 * self.parameter_dim * (1 + math.log(2 * math.pi))

    def kl(self, other: LinearGaussianPolicy, features: Tensor) -> Tensor:
        """``E_s KL(self(.|s) || other(.|s))`` averaged over the ``n x k`` features."""
        p = self.parameter_dim
        L = other.cholesky()
        inv_other = torch.cholesky_inverse(L)
        diff = other.mean(features) - self.mean(features)
        maha = ((diff @ inv_other) * diff).sum(-1).mean()
        trace = torch.trace(inv_other @ self.covariance)
        logdet = torch.linalg.slogdet(other.covariance).logabsdet - torch.linalg.slogdet(self.covariance).logabsdet
        return 0.5 * (trace + maha - p + logdet)

    def fit(
        self,
        features: Tensor,
        parameters: Tensor,
        sample_weights: Tensor,
        *,
        ridge: float = 1e-6,
        covariance: str = "full",
        shrinkage: float = 0.0,
        min_eigenvalue: float = 1e-10,
    ) -> LinearGaussianPolicy:
        """Weighted maximum likelihood of a new policy (the M-step of REPS).

        ``W^T = (Phi^T D Phi + gamma I)^-1 Phi^T D Omega`` and
        ``Sigma = sum_i d_i (w_i - W phi_i)(w_i - W phi_i)^T / Z`` with the unbiased
        weighted normaliser ``Z = ((sum d)^2 - sum d^2) / sum d``, computed with the *new*
        W (Daniel et al. 2014, Table I; Kupcsik et al. 2013).

        Args:
            features: ``n x k`` context features phi(s_i).
            parameters: ``n x p`` sampled omega_i.
            sample_weights: ``n`` non-negative weights d_i (any scale).
            ridge: gamma, the ridge on W (relative to the mean weighted feature power).
            covariance: ``"full"`` or ``"diagonal"`` (only the per-parameter variances).
            shrinkage: ``beta`` in ``Sigma = (1 - beta) Sigma_ML + beta Sigma_old``; a
                covariance learning rate against collapse with few samples in many dimensions.
            min_eigenvalue: Floor on Sigma's eigenvalues.
        """
        features = self._check_features(features)
        parameters = as_tensor("parameters", parameters, ndim=2).to(self.weights)
        d = as_tensor("sample_weights", sample_weights, ndim=1).to(self.weights)
        n = features.shape[0]
        if parameters.shape != (n, self.parameter_dim):
            raise ValueError(f"parameters must be {n} x {self.parameter_dim}; got {tuple(parameters.shape)}")
        if d.shape[0] != n:
            raise ValueError(f"sample_weights must have length {n}; got {d.shape[0]}")
        check_finite("sample_weights", d)
        if (d < 0).any() or d.sum() <= 0:
            raise ValueError("sample_weights must be non-negative with a positive sum")
        if covariance not in ("full", "diagonal"):
            raise ValueError(f"covariance must be 'full' or 'diagonal'; got {covariance!r}")
        if not 0.0 <= shrinkage <= 1.0:
            raise ValueError(f"shrinkage must be in [0, 1]; got {shrinkage}")
        d = d / d.sum()
        k = self.feature_dim
        gram = features.T @ (d[:, None] * features)
        reg = ridge * torch.trace(gram) / k
        W = torch.linalg.solve(
            gram + reg * torch.eye(k, dtype=gram.dtype, device=gram.device), features.T @ (d[:, None] * parameters)
        ).T
        resid = parameters - features @ W.T
        z = (1.0 - (d**2).sum()).clamp_min(1e-12)  # ((sum d)^2 - sum d^2) / sum d with sum d = 1
        if covariance == "full":
            sigma = (resid.T @ (d[:, None] * resid)) / z
        else:
            sigma = torch.diag((d[:, None] * resid**2).sum(0) / z)
        sigma = 0.5 * (sigma + sigma.T)
        if shrinkage > 0:
            sigma = (1 - shrinkage) * sigma + shrinkage * self.covariance
        sigma = floor_eigenvalues(sigma, min_eigenvalue)
        return LinearGaussianPolicy(weights=W, covariance=sigma)


def floor_eigenvalues(matrix: Tensor, floor: float, *, max_condition: float = 1e12) -> Tensor:
    """The symmetric ``matrix`` with its eigenvalues raised to at least ``floor`` and to at
    least ``1/max_condition`` of the largest, so that its Cholesky factor exists in float64."""
    values, vectors = torch.linalg.eigh(matrix)
    values = values.clamp_min(max(floor, float(values.max()) / max_condition))
    return 0.5 * ((vectors * values) @ vectors.T + ((vectors * values) @ vectors.T).T)

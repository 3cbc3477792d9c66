"""GPIRL: nonlinear inverse RL with Gaussian processes (Levine, Popovic, Koltun, NIPS 2011).

The reward is a GP over state features, represented by its values ``u`` at ``m`` inducing
states ``X_u`` and read out everywhere by the mean of the GP conditioned on them
(the "deterministic conditional" of Sec. 4):

    r = K_ru K_uu^-1 u.

The kernel (Sec. 4, eq. 5) is an ARD squared exponential with a small fixed noise term
``2 sigma^2`` that damps the off-diagonal entries of ``K_uu``:

    k(x_i, x_j) = beta exp(-1/2 (x_i - x_j)^T Lambda (x_i - x_j) - 1[i != j] sigma^2 tr(Lambda)),

so ``K_uu = c beta exp(-d/2) + (1 - c) beta I`` and ``K_ru = c beta exp(-d/2)`` with
``c = exp(-1/2 (2 sigma^2) sum_i lambda_i)`` (``gpirlkernel.m``). The kernel and its
hyperprior are one GPyTorch module, :class:`rewardgp.models.kernels.GPIRLKernel`, shared with the
GP reward of continuous IOC.

``u``, ``log Lambda`` and ``log beta`` maximise (eq. 4, ``gpirlopt.m``)

    log P(D | r) + log P(u | X_u, theta) + log P(theta)
      = sum mu_sa log pi_r(a | s)                         soft-optimal policy for r
        - 1/2 u^T K_uu^-1 u - 1/2 log|K_uu| - m/2 log 2 pi
        - 1/2 sum_ij (K_uu^-1)_ij^2                         against high partial correlation
        - sum_i log(lambda_i + 1)                           sparsity of the ARD weights

by L-BFGS as the reference code runs it (``gpirlrun.m``, defaults of ``gpirldefaultparams.m``):
five starts with ``u`` drawn from ``U[0, 1]`` at the inducing states (the first de-meaned),
all from ``Lambda = I``, ``beta = 5``, at the loose tolerance; then one more loose run from
the best ``u`` with the hyperparameters reset; the better of the two is finished tightly.
Inducing states are the demonstrated states plus random others up to 64.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._progress import progress as _progress
from rewardgp.irl._report import ObjectiveReport
from rewardgp.irl.demonstrations import Demonstration
from rewardgp.irl.maxent import SoftLikelihood, check_features, stopping_tolerances
from rewardgp.irl.mdp import TabularMDP
from rewardgp.models.kernels import GPIRLKernel
from rewardgp.optim import OptimizeResult, minimize

__all__ = ["GPIRLConfig", "GPIRLKernel", "GPIRLResult", "gpirl", "inducing_states"]


@dataclass(frozen=True)
class GPIRLConfig:
    """GPIRL's settings; the defaults are the reference code's (``gpirldefaultparams.m``).

    Attributes:
        inducing_count: Inducing states: the demonstrated ones plus random others up to this.
        noise: ``2 sigma^2``, the fixed noise term of the kernel.
        ard_init: Initial ``lambda_i``.
        signal_init: Initial ``beta``.
        initial_rewards: Random starts for ``u``.
        restart_tolerance: The loose tolerance of the starts: the reference stops when
            ``sum |grad| <= 10`` (minFunc's TolFun); here ``max |grad| <= restart_tolerance / n``
            for ``n`` parameters, which implies it.
        final_tolerance: The same for the finishing run (reference: ``1e-5``).
        restart_max_iter: L-BFGS iterations per start (reference: 2000).
        final_max_iter: L-BFGS iterations of the finishing run (reference: 2000).
        tolerance_change: Every run also stops when an iteration changes the objective by less
            than this many nats per demonstrated step (:func:`~rewardgp.irl.maxent.stopping_tolerances`):
            the finishing run's last hundreds of iterations creep along directions that no
            longer change the learned reward's policy (README, "Inverse RL: run times").
        tolerance: Soft value iteration's tolerance inside the objective; ``None``: the one
            ``tolerance_change`` needs (:func:`~rewardgp.irl.maxent.stopping_tolerances`).
    """

    inducing_count: int = 64
    noise: float = 1e-2
    ard_init: float = 1.0
    signal_init: float = 5.0
    initial_rewards: int = 5
    restart_tolerance: float = 10.0
    final_tolerance: float = 1e-5
    restart_max_iter: int = 2000
    final_max_iter: int = 2000
    tolerance_change: float = 1e-7
    tolerance: float | None = None

    def __post_init__(self) -> None:
        if self.inducing_count < 1 or self.initial_rewards < 1:
            raise ValueError(
                f"inducing_count and initial_rewards must be >= 1; got {self.inducing_count}, {self.initial_rewards}"
            )
        positive = ("noise", "ard_init", "signal_init", "restart_tolerance", "final_tolerance", "tolerance_change")
        for name in positive + (("tolerance",) if self.tolerance is not None else ()):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0; got {getattr(self, name)}")


@dataclass(frozen=True)
class GPIRLResult:
    """A fitted GPIRL reward.

    Attributes:
        inducing_states: ``m`` indices of the inducing states in the training MDP.
        inducing_features: ``m x d`` their features ``X_u``.
        inducing_values: ``m`` the learned ``u``.
        inverse_widths: ``d`` the ARD weights ``lambda_i`` (``Lambda = diag``).
        signal_variance: ``beta``.
        noise: ``2 sigma^2``.
        reward: ``S`` learned reward on the training states.
        log_posterior: The objective (log-likelihood plus GP and hyperparameter terms) at the end.
        start_values: The negated objective reached by each loose start, in order (the reset
            restart last).
        optimization: What the finishing run of the optimiser reported.
    """

    inducing_states: Tensor
    inducing_features: Tensor
    inducing_values: Tensor
    inverse_widths: Tensor
    signal_variance: float
    noise: float
    reward: Tensor
    log_posterior: float
    start_values: tuple[float, ...]
    optimization: OptimizeResult

    def reward_for(self, features: Tensor) -> Tensor:
        """The learned reward on other states (``gpirltransfer.m``): ``S' x d`` -> ``S'``."""
        features = check_features(features, like=self.inducing_features, num_features=self.inducing_features.shape[1])
        kernel = GPIRLKernel(self.inducing_features.shape[1], noise=self.noise).to(self.inducing_features)
        log_widths = self.inverse_widths.log()
        log_signal = torch.tensor(math.log(self.signal_variance), dtype=features.dtype, device=features.device)
        with torch.no_grad():
            k_uu, k_uf = kernel.matrices(
                self.inducing_features, features, log_inverse_widths=log_widths, log_signal=log_signal
            )
            alpha, _, _ = _safe_inverse(k_uu, self.inducing_values)
        return k_uf.transpose(0, 1) @ alpha


def inducing_states(
    demonstrations: Demonstration, num_states: int, *, count: int = 64, generator: torch.Generator | None = None
) -> Tensor:
    """The demonstrated states plus random other states up to ``count``, sorted
    (``gpirlgetinducingpoints.m``, mode ``examplesplus``). All demonstrated states are kept
    even when there are more than ``count``."""
    visited = torch.unique(demonstrations.states.reshape(-1).cpu())
    if visited.numel() >= count:
        return visited
    mask = torch.ones(num_states, dtype=torch.bool)
    mask[visited] = False
    others = mask.nonzero().squeeze(-1)
    others = others[torch.randperm(others.numel(), generator=generator)[: count - visited.numel()]]
    return torch.cat([visited, others]).sort().values


def gpirl(
    mdp: TabularMDP,
    features: Tensor,
    demonstrations: Demonstration,
    *,
    config: GPIRLConfig | None = None,
    generator: torch.Generator | None = None,
    callback: Callable[[str, int, float], None] | None = None,
    progress: bool | None = None,
) -> GPIRLResult:
    """Fit GPIRL to demonstrations (``gpirlrun.m``).

    Args:
        mdp: The MDP the demonstrations come from (``discount < 1``).
        features: ``S x d`` state features (the toolkit's ``splittable``).
        demonstrations: The demonstrated trajectories.
        config: Settings; the reference defaults when ``None``.
        generator: Randomness for the inducing states and the random starts.
        callback: Called as ``callback(stage, index, value)``, ``value`` the log posterior (the
            negated objective), e.g. for logging: with ``stage`` ``"evaluation"`` at every
            objective evaluation (line-search trials included; ``index`` counts them over all
            starts from 0, and the last one's ``value`` is ``result.log_posterior``); after the
            loose starts once per start with ``"start"``; at the end with ``"reset"`` (the
            reset restart) and ``"final"``.
        progress: Show progress, one step per objective evaluation (``None``: unless
            ``REWARDGP_PROGRESS=0``).

    Returns:
        A :class:`GPIRLResult`; ``result.reward`` is the learned reward per training state
        and ``result.reward_for(other_features)`` transfers it.
    """
    config = config or GPIRLConfig()
    features = check_features(features, like=mdp.probabilities, num_states=mdp.num_states)
    demonstrations.check(mdp)
    dtype, device = mdp.dtype, mdp.device
    dim = features.shape[1]
    s_u = inducing_states(demonstrations, mdp.num_states, count=config.inducing_count, generator=generator)
    x_u = features[s_u.to(device)]
    m = x_u.shape[0]
    kernel = GPIRLKernel(dim, noise=config.noise).to(dtype=dtype, device=device)
    change, needed = stopping_tolerances(demonstrations, config.tolerance_change)
    likelihood = SoftLikelihood(mdp, demonstrations, tolerance=needed if config.tolerance is None else config.tolerance)

    def objective(params: dict[str, Tensor]) -> Tensor:
        return -log_posterior(params)

    def log_posterior(params: dict[str, Tensor]) -> Tensor:
        u = params["u"]
        raw = kernel.raw_from_logs(params["log_inverse_widths"], params["log_signal"])
        k_uu = kernel.inducing_covariance(x_u, raw)
        if not bool(torch.isfinite(k_uu).all()):
            return torch.full((), -math.inf, dtype=u.dtype, device=u.device)
        alpha, half_log_det, k_inv = _safe_inverse(k_uu, u)
        gp = -0.5 * (u * alpha).sum() - half_log_det - 0.5 * m * math.log(2 * math.pi)  # log N(u; 0, K_uu)
        reward = kernel.cross_covariance(x_u, features, raw).transpose(0, 1) @ alpha
        return likelihood(reward) + gp + kernel.log_prior(k_inv, raw)

    hyper = {
        "log_inverse_widths": torch.full((dim,), math.log(config.ard_init), dtype=dtype, device=device),
        "log_signal": torch.tensor(math.log(config.signal_init), dtype=dtype, device=device),
    }
    # The reference draws every start's reward over all states, then reads it at X_u.
    starts = []
    for k in range(config.initial_rewards):
        r = torch.rand(mdp.num_states, generator=generator, dtype=torch.float64).to(dtype=dtype, device=device)
        if k == 0:
            r = r - r.mean()  # kept in the reference "to ensure reproducibility" of the NIPS results
        starts.append({"u": r[s_u.to(device)], **hyper})
    n_params = m + dim + 1
    loose = config.restart_tolerance / n_params
    pending = iter(starts[1:])
    bar = _progress(desc=f"GPIRL ({len(starts)} starts, then the reset and the finish)", enabled=progress, unit="eval")
    report = ObjectiveReport(bar, None if callback is None else lambda i, v: callback("evaluation", i, v))

    first = minimize(
        report.wrap(objective),
        starts[0],
        restarts=len(starts) - 1,
        sample_init=lambda _g: next(pending),
        restart_max_iter=config.restart_max_iter,
        restart_tolerance_grad=loose,
        max_iter=config.restart_max_iter,
        tolerance_grad=loose,
        tolerance_change=change,
    )
    start_values = [-v for v in (first.restart_values or (first.value,))]
    if callback is not None:
        for index, value in enumerate(start_values):
            callback("start", index, value)
    # Restart from the best u with the hyperparameters reset (deterministic, so once), then
    # finish the better of the two tightly.
    reset = {"u": first.params["u"], **hyper}
    bar.set_postfix(phase="reset and finish", best_start=f"{max(start_values):.6g}")
    final = minimize(
        report.wrap(objective),
        first.params,
        restarts=1,
        sample_init=lambda _g: reset,
        restart_max_iter=config.restart_max_iter,
        restart_tolerance_grad=loose,
        max_iter=config.final_max_iter,
        tolerance_grad=config.final_tolerance / n_params,
        tolerance_change=change,
    )
    bar.close()
    start_values.append(-final.restart_values[1])
    if callback is not None:
        callback("reset", 0, start_values[-1])
        callback("final", 0, -final.value)
    params = final.params
    with torch.no_grad():
        k_uu, k_uf = kernel.matrices(
            x_u, features, log_inverse_widths=params["log_inverse_widths"], log_signal=params["log_signal"]
        )
        alpha, _, _ = _safe_inverse(k_uu, params["u"])
        reward = k_uf.transpose(0, 1) @ alpha
    return GPIRLResult(
        inducing_states=s_u,
        inducing_features=x_u,
        inducing_values=params["u"],
        inverse_widths=params["log_inverse_widths"].exp(),
        signal_variance=float(params["log_signal"].exp()),
        noise=config.noise,
        reward=reward,
        log_posterior=-final.value,
        start_values=tuple(start_values),
        optimization=final,
    )


def _safe_inverse(k: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``K^-1 y``, ``1/2 log|K|`` and ``K^-1`` by Cholesky, or by SVD where Cholesky fails
    (``gpirlsafeinv.m``)."""
    chol, info = torch.linalg.cholesky_ex(k)
    if int(info) == 0:
        k_inv = torch.cholesky_inverse(chol)
        return k_inv @ y, torch.log(torch.diagonal(chol)).sum(), k_inv
    u_mat, s, vh = torch.linalg.svd(k)
    k_inv = vh.transpose(0, 1) @ torch.diag(1.0 / s) @ u_mat.transpose(0, 1)
    return k_inv @ y, 0.5 * torch.log(s).sum(), k_inv

"""Maximum entropy IRL (Ziebart et al. 2008) with a reward linear in state features.

The reward is ``r = F w`` for state features ``F`` (``S x d``). The demonstrator is modelled
as soft-optimal for ``r`` (the "linear MDP" of Levine et al. 2011: ``pi = exp(Q - V)``
from soft value iteration), and ``w`` maximises the log-likelihood of the demonstrated
actions, ``L(w) = sum_{s,a} mu_sa(s, a) log pi_w(a | s)``.

Its gradient is ``dL/dw = F^T (mu_s - D)``: the demonstrated state counts minus the
discounted visitation ``D = (I - gamma P_pi^T)^-1 d_0`` from the start weights
``d_0 = mu_s - gamma P^T mu_sa`` (Demonstration.start_weights); here it comes from autograd
through soft value iteration's implicit gradient, which is the same expression. L-BFGS
runs through the shared :func:`rewardgp.optim.minimize`.

The toolkit (``MaxEnt/maxentrun.m``) also appends a constant feature; a constant reward
changes no soft-optimal policy, so it would only add a flat direction and is left out.

The finite-horizon variant on a discretised continuous task (:func:`discretized_maxent`) is the
tabular baseline of continuous IOC (Levine and Koltun 2012, section 7).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite
from rewardgp._progress import progress as _progress
from rewardgp.irl._report import ObjectiveReport
from rewardgp.irl.demonstrations import Demonstration
from rewardgp.irl.ioc.data import ControlTask, Trajectories
from rewardgp.irl.mdp import TabularMDP
from rewardgp.irl.soft_vi import soft_value_iteration, soft_value_iteration_finite
from rewardgp.optim import OptimizeResult, minimize


@dataclass(frozen=True)
class MaxEntResult:
    """A fitted MaxEnt IRL reward.

    Attributes:
        weights: ``d`` reward weights ``w``.
        reward: ``S`` learned reward ``F w`` on the training MDP's states.
        log_likelihood: ``L(w)`` of the demonstrated actions at the optimum (minus the L2 term).
        optimization: What the optimiser reported.
    """

    weights: Tensor
    reward: Tensor
    log_likelihood: float
    optimization: OptimizeResult

    def reward_for(self, features: Tensor) -> Tensor:
        """The learned reward on other states (a transfer world): ``S' x d`` features -> ``S'``."""
        features = check_features(features, like=self.weights, num_features=self.weights.shape[0])
        return features @ self.weights


class SoftLikelihood:
    """The log-likelihood ``sum mu_sa log pi_r(a | s)`` of demonstrations as a function of a
    state reward, warm-starting each soft value iteration from the previous solution.

    Shared by MaxEnt IRL and GPIRL (``linearvalueiteration`` + ``logpolicy .* mu_sa``).

    Args:
        mdp: The MDP (``discount < 1``).
        demonstrations: The demonstrations.
        tolerance: Soft value iteration's tolerance (tight: L-BFGS's line search compares
            values that differ by little).
    """

    def __init__(self, mdp: TabularMDP, demonstrations: Demonstration, *, tolerance: float = 1e-10) -> None:
        if not isinstance(demonstrations, Demonstration):
            raise ValueError(f"demonstrations must be a Demonstration; got {type(demonstrations).__name__}")
        self.mdp = mdp
        self.counts = demonstrations.state_action_counts(mdp)
        self.tolerance = tolerance
        self._values: Tensor | None = None

    def __call__(self, reward: Tensor) -> Tensor:
        """``reward`` ``S`` -> the scalar log-likelihood, differentiable in ``reward``."""
        solution = soft_value_iteration(self.mdp, reward, tolerance=self.tolerance, initial_values=self._values)
        if torch.isfinite(solution.values).all():
            self._values = solution.values.detach()
        return (self.counts * solution.log_policy).sum()


def maxent_irl(
    mdp: TabularMDP,
    features: Tensor,
    demonstrations: Demonstration,
    *,
    l2: float = 0.0,
    init: Tensor | None = None,
    max_iter: int = 500,
    tolerance_grad: float = 1e-7,
    tolerance: float = 1e-10,
    progress: bool | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> MaxEntResult:
    """Fit MaxEnt IRL weights by maximum likelihood of the demonstrated actions.

    Args:
        mdp: The MDP the demonstrations come from (``discount < 1``).
        features: ``S x d`` state features (any: one-hot states, distances, indicators).
        demonstrations: The demonstrated state-action trajectories.
        l2: Weight of an optional ``l2/2 ||w||^2`` penalty (0, as the toolkit, by default).
        init: ``d`` starting weights; zeros by default (deterministic).
        max_iter: L-BFGS iterations.
        tolerance_grad: L-BFGS gradient tolerance.
        tolerance: Soft value iteration's tolerance.
        progress: Show progress, one step per objective evaluation (``None``: unless
            ``REWARDGP_PROGRESS=0``).
        callback: Called as ``callback(evaluation, value)`` at every objective evaluation (line
            search trials included, from 0) with the maximised ``L(w) - l2/2 ||w||^2``; the last
            is ``-result.optimization.value``.

    Returns:
        A :class:`MaxEntResult`; ``result.reward`` is the learned reward per training state
        and ``result.reward_for(other_features)`` transfers it.
    """
    features = check_features(features, like=mdp.probabilities, num_states=mdp.num_states)
    if l2 < 0:
        raise ValueError(f"l2 must be >= 0; got {l2}")
    demonstrations.check(mdp)
    likelihood = SoftLikelihood(mdp, demonstrations, tolerance=tolerance)
    w0 = torch.zeros(features.shape[1], dtype=mdp.dtype, device=mdp.device) if init is None else init
    w0 = as_tensor("init", w0, ndim=1)
    if w0.shape[0] != features.shape[1]:
        raise ValueError(f"init must have {features.shape[1]} entries (one per feature); got {w0.shape[0]}")

    def objective(params: dict[str, Tensor]) -> Tensor:
        w = params["weights"]
        return -likelihood(features @ w) + 0.5 * l2 * (w * w).sum()

    with _progress(desc="MaxEnt IRL", enabled=progress, unit="eval") as bar:
        result = minimize(
            ObjectiveReport(bar, callback).wrap(objective),
            {"weights": w0},
            max_iter=max_iter,
            tolerance_grad=tolerance_grad,
        )
    weights = result.params["weights"]
    return MaxEntResult(
        weights=weights,
        reward=features @ weights,
        log_likelihood=-(result.value - 0.5 * l2 * float((weights * weights).sum())),
        optimization=result,
    )


def check_features(
    features: object, *, like: Tensor, num_states: int | None = None, num_features: int | None = None
) -> Tensor:
    """Validate ``S x d`` state features with ``like``'s dtype and device."""
    features = as_tensor("features", features, ndim=2)
    if features.dtype != like.dtype or features.device != like.device:
        raise ValueError(
            f"features must have dtype {like.dtype} on {like.device}; got {features.dtype} on {features.device}"
        )
    if num_states is not None and features.shape[0] != num_states:
        raise ValueError(f"features must have one row per state ({num_states}); got {features.shape[0]}")
    if num_features is not None and features.shape[1] != num_features:
        raise ValueError(f"features must have {num_features} columns; got {features.shape[1]}")
    check_finite("features", features)
    return features


class DiscreteTask(Protocol):
    """A task discretised into a finite-horizon tabular MDP (e.g. ``Plane.discretize``).

    Attributes:
        mdp: The MDP (discount 1).
        features: ``S x A x F`` features of each state-action pair.
    """

    mdp: TabularMDP
    features: Tensor

    def state_weights(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Indices and interpolation weights (``... x K`` each) of continuous states."""
        ...

    def action_weights(self, controls: Tensor) -> tuple[Tensor, Tensor]:
        """Indices and interpolation weights (``... x K`` each) of continuous controls."""
        ...


@dataclass(frozen=True)
class DiscreteMaxEntResult:
    """MaxEnt IRL on a discretised task.

    Attributes:
        weights: ``F`` learned weights of the discrete task's features.
        log_likelihood: The demonstrations' (fractional) log-likelihood at ``weights``.
        seconds: Wall time of the fit.
        iterations: L-BFGS iterations.
    """

    weights: Tensor
    log_likelihood: float
    seconds: float
    iterations: int


def discretized_maxent(
    discrete: DiscreteTask,
    task: ControlTask,
    demos: Trajectories,
    *,
    l2: float = 1e-6,
    max_iter: int = 500,
    progress: bool | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> DiscreteMaxEntResult:
    """Finite-horizon MaxEnt IRL (Ziebart et al. 2008) on a discretised task, the baseline of
    Levine and Koltun 2012 (section 7), as the reference code's ``MaxEnt/maxentrun.m``.

    Each demonstrated step ``(x_{t-1}, u_t)`` is spread over the discrete state-action pairs by
    the product of its state and action interpolation weights; the likelihood
    ``sum_t sum_{s,a} mu_t(s, a) log pi_t(a | s)`` of the time-indexed soft-optimal policy for
    ``r = F w`` (soft value iteration over the horizon, :mod:`rewardgp.irl.soft_vi`) is maximised
    by the shared L-BFGS.

    Args:
        discrete: The discretised task.
        task: The continuous task (for the demonstrations' states).
        demos: The demonstrations.
        l2: A small ``l2/2 ||w||^2`` keeping the weights finite where the data leave a direction free.
        max_iter: L-BFGS iterations.
        progress: Show progress, one step per objective evaluation (``None``: unless
            ``REWARDGP_PROGRESS=0``).
        callback: Called as ``callback(evaluation, value)`` at every objective evaluation with
            the maximised (penalised) log-likelihood, as in :func:`maxent_irl`.
    """
    started = time.perf_counter()
    mdp = discrete.mdp
    with torch.no_grad():
        states = task.rollout(demos.starts, demos.controls)
    previous = torch.cat([demos.starts.unsqueeze(1), states[:, :-1]], dim=1)  # N x T x d_x
    s_idx, s_w = discrete.state_weights(previous)
    a_idx, a_w = discrete.action_weights(demos.controls)
    T = demos.controls.shape[1]
    S, A = mdp.num_states, mdp.num_actions
    pair = s_idx.unsqueeze(-1) * A + a_idx.unsqueeze(-2)  # N x T x K x K
    weight = s_w.unsqueeze(-1) * a_w.unsqueeze(-2)
    counts = torch.zeros(T, S * A, dtype=mdp.dtype, device=mdp.device)
    time_index = torch.arange(T, device=mdp.device).view(1, T, 1, 1).expand_as(pair)
    counts.index_put_((time_index.reshape(-1), pair.reshape(-1)), weight.reshape(-1).to(mdp.dtype), accumulate=True)
    counts = counts.view(T, S, A)
    features = discrete.features

    def objective(params: dict[str, Tensor]) -> Tensor:
        w = params["w"]
        solution = soft_value_iteration_finite(mdp, features @ w, horizon=T)
        return -(counts * solution.log_policy).sum() + 0.5 * l2 * (w * w).sum()

    w0 = torch.zeros(features.shape[-1], dtype=mdp.dtype, device=mdp.device)
    with _progress(desc="discretised MaxEnt", enabled=progress, unit="eval") as bar:
        result = minimize(
            ObjectiveReport(bar, callback).wrap(objective), {"w": w0}, max_iter=max_iter, tolerance_grad=1e-7
        )
    w = result.params["w"]
    return DiscreteMaxEntResult(
        weights=w,
        log_likelihood=-(result.value - 0.5 * l2 * float((w * w).sum())),
        seconds=time.perf_counter() - started,
        iterations=result.iterations,
    )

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
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite
from rewardgp.irl.demonstrations import Demonstration
from rewardgp.irl.mdp import TabularMDP
from rewardgp.irl.soft_vi import soft_value_iteration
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

    result = minimize(objective, {"weights": w0}, max_iter=max_iter, tolerance_grad=tolerance_grad)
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

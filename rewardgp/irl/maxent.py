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

The finite-horizon maximum causal entropy learner (:func:`mce_irl`, Ziebart 2010, chapters 9-10) is
the counterpart of imitation's ``MCEIRL``: it matches the demonstrations' discounted state
occupancy ``sum_{t<T} gamma^t D_t`` (given, or counted from demonstrations), by L-BFGS on the
convex dual instead of imitation's Adam steps. Its rows are ``D_0..D_{T-1}``, imitation's
``D_0..D_T``: :mod:`rewardgp.irl.imitation_compat` states the correspondence.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from rewardgp._checks import as_int, as_tensor, check_finite, check_like
from rewardgp._progress import progress as _progress
from rewardgp.irl._report import ObjectiveReport
from rewardgp.irl.demonstrations import Demonstration
from rewardgp.irl.ioc.data import ControlTask, Trajectories
from rewardgp.irl.mdp import TabularMDP
from rewardgp.irl.soft_vi import soft_value_iteration, soft_value_iteration_finite, state_visitation_finite
from rewardgp.optim import OptimizeResult, minimize


def linear_reward(weights: Tensor, features: Tensor) -> Tensor:
    """``F w``: the reward linear in ``d`` weights on ``S x d`` features, checked against them."""
    features = check_features(features, like=weights, num_features=weights.shape[0])
    return features @ weights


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
        return linear_reward(self.weights, features)


#: The default ``l2`` of :func:`maxent_irl`: a ``N(0, I / 0.3)`` prior on the weights (standard
#: deviation 1.8 for features of order one). Without it the likelihood of a few demonstrations
#: leaves directions free that L-BFGS follows to its iteration budget. Of 0.1, 0.3, 1 and 3, 0.3
#: lowered the EVD against ``l2 = 0`` at every number of demonstrations on objectworld and
#: highway; 1 and 3 overshrink highway's weights at 2-4 demonstrations (README, "Inverse RL:
#: run times"; ``benchmarks/results/irl_evd_*.txt``).
DEFAULT_L2 = 0.3

#: The default stop on the objective's change, in nats per demonstrated step (see
#: :func:`stopping_tolerances`).
DEFAULT_TOLERANCE_CHANGE = 1e-8


def stopping_tolerances(demonstrations: Demonstration, tolerance_change: float) -> tuple[float, float]:
    """The L-BFGS change tolerance and the soft value iteration tolerance it needs.

    The log-likelihood sums ``log pi(a | s) = Q(s, a) - V(s)`` over the ``n`` demonstrated steps,
    so a sup-norm error ``eps`` in ``V`` (and ``gamma eps`` in ``Q``) moves it by at most
    ``2 eps n``. Stopping when a step changes the objective by less than ``tolerance_change``
    nats per step (``tolerance_change * n`` in all) is only meaningful when the objective is
    that accurate, so ``eps = tolerance_change / 20`` keeps its error under a tenth of it.

    Args:
        demonstrations: The demonstrations (``n`` = their number of steps).
        tolerance_change: Nats per demonstrated step.

    Returns:
        ``(absolute change tolerance for L-BFGS, soft value iteration tolerance)``.
    """
    if not tolerance_change > 0:
        raise ValueError(f"tolerance_change must be > 0; got {tolerance_change}")
    steps = demonstrations.num_trajectories * demonstrations.horizon
    return tolerance_change * steps, tolerance_change / 20.0


class SoftLikelihood:
    """The log-likelihood ``sum mu_sa log pi_r(a | s)`` of demonstrations as a function of a
    state reward, warm-starting each soft value iteration from the previous solution.

    Shared by MaxEnt IRL and GPIRL (``linearvalueiteration`` + ``logpolicy .* mu_sa``).

    Args:
        mdp: The MDP (``discount < 1``).
        demonstrations: The demonstrations.
        tolerance: Soft value iteration's tolerance (:func:`stopping_tolerances` ties it to the
            optimiser's stop; it may be changed between calls).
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
    l2: float = DEFAULT_L2,
    init: Tensor | None = None,
    max_iter: int = 500,
    tolerance_grad: float = 1e-7,
    tolerance_change: float = DEFAULT_TOLERANCE_CHANGE,
    tolerance: float | None = None,
    progress: bool | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> MaxEntResult:
    """Fit MaxEnt IRL weights by maximum likelihood of the demonstrated actions.

    Args:
        mdp: The MDP the demonstrations come from (``discount < 1``).
        features: ``S x d`` state features (any: one-hot states, distances, indicators).
        demonstrations: The demonstrated state-action trajectories.
        l2: Weight of the ``l2/2 ||w||^2`` penalty, a Gaussian prior ``N(0, I / l2)`` on the
            weights (:data:`DEFAULT_L2`; the toolkit uses 0, which leaves the weights free to
            grow along directions the demonstrations do not pin down).
        init: ``d`` starting weights; zeros by default (deterministic).
        max_iter: L-BFGS iterations.
        tolerance_grad: L-BFGS gradient tolerance.
        tolerance_change: Stop when a step changes the objective by less than this many nats
            per demonstrated step (:func:`stopping_tolerances`).
        tolerance: Soft value iteration's tolerance; ``None``: the one ``tolerance_change``
            needs (:func:`stopping_tolerances`).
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
    change, needed = stopping_tolerances(demonstrations, tolerance_change)
    if tolerance is not None and not tolerance > 0:
        raise ValueError(f"tolerance must be > 0 or None; got {tolerance}")
    likelihood = SoftLikelihood(mdp, demonstrations, tolerance=needed if tolerance is None else tolerance)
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
            tolerance_change=change,
        )
    weights = result.params["weights"]
    return MaxEntResult(
        weights=weights,
        reward=features @ weights,
        log_likelihood=-(result.value - 0.5 * l2 * float((weights * weights).sum())),
        optimization=result,
    )


#: Relative error allowed in an occupancy's total (see :func:`check_occupancy`).
OCCUPANCY_RTOL = 1e-6


@dataclass(frozen=True)
class MCEIRLResult:
    """A fitted finite-horizon maximum causal entropy IRL reward and the occupancies it gives.

    Attributes:
        weights: ``d`` reward weights ``w``.
        reward: ``S`` learned state reward ``F w``.
        policy: ``T x S x A`` the soft-optimal time-varying policy ``pi_t(a | s)`` for it.
        visitation: ``T x S`` its state distributions ``D_t``, ``t = 0..T-1``.
        occupancy: ``S`` its discounted occupancy ``sum_{t<T} gamma^t D_t``.
        target: ``S`` the occupancy that was matched (given or from the demonstrations).
        dual: The dual ``d_0 . V_0(r) - r . target`` at the optimum (without the L2 term); for
            deterministic dynamics and demonstration input, minus the mean log-probability of
            the demonstrated trajectories.
        optimization: What the optimiser reported.
    """

    weights: Tensor
    reward: Tensor
    policy: Tensor
    visitation: Tensor
    occupancy: Tensor
    target: Tensor
    dual: float
    optimization: OptimizeResult

    def reward_for(self, features: Tensor) -> Tensor:
        """The learned reward on other states (a transfer world): ``S' x d`` features -> ``S'``."""
        return linear_reward(self.weights, features)


class CausalEntropyDual:
    """The dual of finite-horizon maximum causal entropy as a function of a state reward.

    ``g(r) = d_0 . V_0(r) - r . mu`` with ``V_0`` the soft value at ``t = 0`` over the horizon
    (:func:`~rewardgp.irl.soft_vi.soft_value_iteration_finite`, ``V_T = 0``) and ``mu`` the
    target discounted occupancy. It is convex, and its gradient is
    ``sum_{t<T} gamma^t D_t - mu``, the learner's occupancy minus the target (Ziebart 2010,
    chapter 9; the quantity imitation's ``MCEIRL`` steps along), here by autograd through the
    sweeps' adjoint.

    Args:
        mdp: The MDP (any discount in ``[0, 1]``).
        target: ``S`` discounted occupancy ``mu``.
        horizon: ``T``.
    """

    def __init__(self, mdp: TabularMDP, target: Tensor, *, horizon: int) -> None:
        self.mdp = mdp
        self.horizon = as_int("horizon", horizon, minimum=1)
        self.target = check_occupancy(mdp, target, horizon=self.horizon)

    def __call__(self, reward: Tensor) -> Tensor:
        """``reward`` ``S`` -> the scalar dual, differentiable in ``reward``."""
        solution = soft_value_iteration_finite(self.mdp, reward, horizon=self.horizon)
        return self.mdp.initial @ solution.values[0] - reward @ self.target


def mce_irl(
    mdp: TabularMDP,
    features: Tensor,
    demonstrations: Demonstration | Sequence[Demonstration] | Tensor,
    *,
    horizon: int,
    l2: float = 0.0,
    init: Tensor | None = None,
    max_iter: int = 500,
    tolerance_grad: float = 1e-9,
    progress: bool | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> MCEIRLResult:
    """Finite-horizon maximum causal entropy IRL (Ziebart 2010, chapters 9-10): imitation's ``MCEIRL``.

    Finds ``w`` whose soft-optimal time-varying policy for ``r = F w`` over ``T`` steps visits
    states, discounted by the MDP's ``gamma``, as the demonstrations did: ``F^T (D - mu) = 0``
    with ``D = sum_{t<T} gamma^t D_t`` from the MDP's initial distribution. It minimises the
    convex :class:`CausalEntropyDual` (plus ``l2/2 ||w||^2``) by the shared L-BFGS; where the
    features let ``F^T mu`` be matched, the learned occupancy matches it in feature space.

    The discount is the MDP's (``TabularMDP.from_model(..., discount=...)``): imitation's
    ``MCEIRL(discount=...)``. The occupancy counts ``D_0..D_{T-1}``, the states actions are
    taken in; imitation's counts ``D_0..D_T`` (see :mod:`rewardgp.irl.imitation_compat`).

    Args:
        mdp: The MDP, ``discount`` in ``[0, 1]``.
        features: ``S x d`` state features (one-hot states, seals' observation matrix, ...).
        demonstrations: What to match, one of:

            - a :class:`Demonstration` (``N x T`` states; actions are not needed for a state
              reward) or a sequence of them of different lengths, each ``<= horizon``
              (:meth:`Demonstration.from_ragged_trajectories`): ``D_t`` is estimated by the
              trajectories that reach step ``t``, and every step must be reached by one;
            - a ``T x S`` tensor of state distributions ``D_t``, ``t = 0..T-1``, discounted here;
            - an ``S`` tensor, the discounted occupancy ``sum_{t<T} gamma^t D_t`` itself.

            Occupancies must sum to ``sum_{t<T} gamma^t`` (``T`` undiscounted); imitation's
            ``T + 1`` rows are refused with how to convert them.
        horizon: ``T``, the number of actions per trajectory.
        l2: Weight of an optional ``l2/2 ||w||^2`` penalty.
        init: ``d`` starting weights; zeros by default.
        max_iter: L-BFGS iterations.
        tolerance_grad: L-BFGS stops when every entry of ``F^T (D - mu) + l2 w`` is below this
            (with one-hot features: the largest occupancy error, imitation's ``linf_eps``), or
            when a step no longer changes the dual in its dtype (at about 1e-8 in float64).
        progress: Show progress, one step per objective evaluation (``None``: unless
            ``REWARDGP_PROGRESS=0``).
        callback: Called as ``callback(evaluation, value)`` at every objective evaluation with
            the maximised ``-(dual + l2/2 ||w||^2)``, as in :func:`maxent_irl`.

    Returns:
        An :class:`MCEIRLResult` with the learned reward, its policy and occupancies.

    Raises:
        ValueError: For bad input, and when the dual has no minimum (a target that no policy
            reaches from the MDP's initial distribution, with ``l2 = 0``).
    """
    horizon = as_int("horizon", horizon, minimum=1)
    features = check_features(features, like=mdp.probabilities, num_states=mdp.num_states)
    if not l2 >= 0:
        raise ValueError(f"l2 must be >= 0; got {l2}")
    if isinstance(demonstrations, Tensor):
        target = check_occupancy(mdp, demonstrations, horizon=horizon)
    else:
        target = discounted_occupancy(demonstrated_visitation(mdp, demonstrations, horizon=horizon), mdp.discount)
    dual = CausalEntropyDual(mdp, target, horizon=horizon)
    w0 = torch.zeros(features.shape[1], dtype=mdp.dtype, device=mdp.device) if init is None else init
    w0 = as_tensor("init", w0, ndim=1)
    if w0.shape[0] != features.shape[1]:
        raise ValueError(f"init must have {features.shape[1]} entries (one per feature); got {w0.shape[0]}")

    def objective(params: dict[str, Tensor]) -> Tensor:
        w = params["weights"]
        value = dual(features @ w) + 0.5 * l2 * (w * w).sum()
        if not torch.isfinite(value):
            raise ValueError(
                "the MCE IRL dual has no minimum (the weights grew until the soft values overflowed): no reward "
                "F w makes the occupancy match the target, which some policy would have to reach from the "
                "MDP's initial distribution; check that the demonstrations start where mdp.initial does and "
                "use the MDP's dynamics, or pass l2 > 0"
            )
        return value

    with _progress(desc="MCE IRL", enabled=progress, unit="eval") as bar:
        result = minimize(
            ObjectiveReport(bar, callback).wrap(objective),
            {"weights": w0},
            max_iter=max_iter,
            tolerance_grad=tolerance_grad,
            # The dual rounds at eps |V_0|, which a change-based stop mistakes for convergence with
            # the occupancy still 1e-7 off: stop on the gradient, or when a step changes nothing.
            tolerance_change=0.0,
        )
    weights = result.params["weights"]
    reward = features @ weights
    with torch.no_grad():
        solution = soft_value_iteration_finite(mdp, reward, horizon=horizon)
        visitation = state_visitation_finite(mdp, solution, horizon=horizon)
    return MCEIRLResult(
        weights=weights,
        reward=reward,
        policy=solution.policy,
        visitation=visitation,
        occupancy=discounted_occupancy(visitation, mdp.discount),
        target=target,
        dual=result.value - 0.5 * l2 * float((weights * weights).sum()),
        optimization=result,
    )


def discounted_occupancy(visitation: Tensor, discount: float) -> Tensor:
    """``sum_t gamma^t D_t``: ``... x T x S`` state distributions in, ``... x S`` out."""
    visitation = as_tensor("visitation", visitation)
    if visitation.dim() < 2:
        raise ValueError(f"visitation must have shape ... x T x S; got {tuple(visitation.shape)}")
    steps = torch.arange(visitation.shape[-2], dtype=visitation.dtype, device=visitation.device)
    return (float(discount) ** steps) @ visitation


def demonstrated_visitation(
    mdp: TabularMDP, demonstrations: Demonstration | Sequence[Demonstration], *, horizon: int
) -> Tensor:
    """``T x S`` empirical state distributions: row ``t`` counts the states at step ``t`` of the
    trajectories that reach ``t``, divided by their number.

    Args:
        mdp: The MDP the states belong to.
        demonstrations: One :class:`Demonstration` or several (of different lengths, each at
            most ``horizon`` steps), together reaching every step ``t < horizon``.
        horizon: ``T``.
    """
    horizon = as_int("horizon", horizon, minimum=1)
    groups = [demonstrations] if isinstance(demonstrations, Demonstration) else list(demonstrations)
    if not groups or not all(isinstance(group, Demonstration) for group in groups):
        raise ValueError(
            "demonstrations must be a Demonstration, a non-empty sequence of them, or an occupancy tensor; got "
            f"{type(demonstrations).__name__}"
        )
    counts = torch.zeros(horizon, mdp.num_states, dtype=mdp.dtype, device=mdp.device)
    reached = torch.zeros(horizon, dtype=mdp.dtype, device=mdp.device)
    for group in groups:
        group.check(mdp)
        if group.horizon > horizon:
            raise ValueError(
                f"demonstrations have {group.horizon} steps, more than the horizon {horizon}; keep their first "
                f"{horizon}: Demonstration(states[:, :{horizon}], actions[:, :{horizon}])"
            )
        steps = torch.arange(group.horizon, device=mdp.device).expand(group.num_trajectories, -1)
        states = group.states.to(mdp.device)
        counts.index_put_((steps.reshape(-1), states.reshape(-1)), counts.new_ones(states.numel()), accumulate=True)
        reached[: group.horizon] += group.num_trajectories
    if not bool((reached > 0).all()):
        first = int((reached == 0).nonzero()[0])
        raise ValueError(
            f"demonstrations must reach every step of the horizon {horizon}; none reaches step {first} "
            "(pass horizon equal to the longest demonstration)"
        )
    return counts / reached.unsqueeze(-1)


def check_occupancy(mdp: TabularMDP, occupancy: object, *, horizon: int) -> Tensor:
    """Validate an occupancy for a horizon-``T`` learner; return it as the ``S`` discounted sum.

    Accepts ``T x S`` state distributions (discounted here) or the ``S`` discounted sum,
    non-negative, summing to ``sum_{t<T} gamma^t`` times the initial distribution's total.
    imitation's ``T + 1`` rows (and its ``Dcum``, summing to ``sum_{t<=T} gamma^t``) are refused
    with the conversion.
    """
    occupancy = as_tensor("occupancy", occupancy, ndim=(1, 2))
    check_like("occupancy", occupancy, mdp.probabilities, "the MDP")
    check_finite("occupancy", occupancy)
    if occupancy.shape[-1] != mdp.num_states:
        raise ValueError(f"occupancy must have {mdp.num_states} columns (one per state); got {occupancy.shape[-1]}")
    gamma = mdp.discount
    if occupancy.dim() == 2:
        if occupancy.shape[0] == horizon + 1:
            raise ValueError(
                f"occupancy has T + 1 = {horizon + 1} rows, imitation's convention (D_0..D_T from "
                f"mce_occupancy_measures); the learner counts the T = {horizon} states actions are taken in: "
                f"pass D[:{horizon}]"
            )
        if occupancy.shape[0] != horizon:
            raise ValueError(f"occupancy must have T = {horizon} rows (D_0..D_T-1); got {occupancy.shape[0]}")
        occupancy = discounted_occupancy(occupancy, gamma)
    if (occupancy < 0).any():
        index = int((occupancy < 0).nonzero()[0])
        raise ValueError(f"occupancy must be non-negative; got {occupancy[index].item()} at state {index}")
    mass = float(mdp.initial.sum())
    expected = mass * sum(gamma**t for t in range(horizon))
    total = float(occupancy.sum())
    # Loose enough for occupancies computed in float32 (a seals matrix as it is), far tighter than
    # the 1/T by which imitation's T + 1 rows overshoot.
    slack = max(OCCUPANCY_RTOL, 1024 * torch.finfo(mdp.dtype).eps) * expected
    if not abs(total - expected) <= slack:
        imitation = expected + mass * gamma**horizon
        hint = ""
        if abs(total - imitation) <= slack:
            hint = (
                f": it sums as imitation's Dcum, which also counts D_T, the state after the last action; subtract "
                f"gamma^T D_T (D[{horizon}] of mce_occupancy_measures) or pass D[:{horizon}]"
            )
        raise ValueError(
            f"occupancy must sum to sum_(t<T) gamma^t = {expected:.10g} for T = {horizon}, gamma = {gamma:g}; "
            f"got {total:.10g}{hint}"
        )
    return occupancy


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

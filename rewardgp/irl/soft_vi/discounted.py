"""Discounted infinite-horizon solves: soft and hard value iteration, policy evaluation, visitation.

Each iterates to a tolerance and differentiates *implicitly*: the backward pass solves one linear
system with the policy's transition matrix at the fixed point instead of backpropagating through
hundreds of unrolled sweeps, which gives the same gradient at a fraction of the time and memory.

Two accelerations keep the iterations short, neither changing the fixed point:

- value iterations (soft, hard, policy evaluation) use MacQueen's bounds: with
  ``delta = T V - V``, ``V* in [T V + c min(delta), T V + c max(delta)]``, ``c = gamma / (1 - gamma)``,
  for any monotone ``T`` with ``T(V + k) = T V + gamma k``. Each iterate moves to the midpoint and
  stops when the half-width is below the tolerance (a guaranteed sup-norm error). The error
  then shrinks at the rate the policy mixes, not at ``gamma``.
- flow iterations ``x = b + gamma P_pi^T x`` (visitation frequencies, the adjoint solves) start
  from ``b / (1 - gamma)``, whose total is already the solution's, so the error has no
  component along the stationary distribution, the slowest mode.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from rewardgp.irl.mdp import TabularMDP
from rewardgp.irl.soft_vi.backup import _log_normalize, _SoftBackup
from rewardgp.irl.soft_vi.checks import (
    _check_discounted,
    _check_limits,
    _check_start,
    _initial_values,
    check_policy,
    state_action_reward,
)
from rewardgp.irl.soft_vi.solutions import HardSolution, SoftSolution

DEFAULT_TOLERANCE = 1e-8
DEFAULT_MAX_ITERATIONS = 100_000


def soft_value_iteration(
    mdp: TabularMDP,
    reward: Tensor,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    initial_values: Tensor | None = None,
    implicit: bool = True,
) -> SoftSolution:
    """Soft value iteration to a tolerance, discounted infinite horizon.

    Ziebart 2010, eqs. 9.1-9.3 with discount; Levine et al. 2011's ``linearvalueiteration``.

    Args:
        mdp: The MDP (``discount < 1``).
        reward: ``... x S`` or ``... x S x A`` rewards.
        tolerance: Guaranteed sup-norm error of ``V`` at the stop (raised to what float
            rounding can certify, a few ulps of ``max |V|`` times ``gamma / (1 - gamma)``).
        max_iterations: A bound on sweeps; reaching it warns and returns ``converged=False``.
        initial_values: ``... x S`` values to start from (a warm start); zeros by default.
        implicit: Differentiate by implicit differentiation at the fixed point (one linear
            solve in backward). ``False`` backpropagates through every sweep (for checks).

    Returns:
        A :class:`SoftSolution`; gradients flow from all its tensors to ``reward``.
    """
    _check_discounted(mdp)
    tolerance, max_iterations = _check_limits(tolerance, max_iterations)
    r = state_action_reward(mdp, reward)
    v0 = _initial_values(mdp, r, initial_values)
    if implicit:
        stats: dict[str, object] = {}
        values = _SoftFixedPoint.apply(r, v0, mdp, tolerance, max_iterations, stats)
        iterations, converged = int(stats["iterations"]), bool(stats["converged"])
    else:
        values, iterations, converged = _iterate_values(
            lambda v: torch.logsumexp(torch.add(r, mdp.expected(v), alpha=mdp.discount), -1),
            v0,
            mdp.discount,
            tolerance,
            max_iterations,
            accelerate=False,
        )
    q = r + mdp.discount * mdp.expected(values)
    log_policy = _log_normalize(q.transpose(-1, -2)).transpose(-1, -2)
    return SoftSolution(values=values, q_values=q, log_policy=log_policy, iterations=iterations, converged=converged)


def value_iteration(
    mdp: TabularMDP,
    reward: Tensor,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> HardSolution:
    """Hard (Bellman optimality) value iteration to a tolerance, discounted infinite horizon.

    ``V(s) = max_a r(s, a) + gamma sum_s' P(s' | s, a) V(s')``; the toolkit's
    ``stdvalueiteration``. Not differentiable (the greedy policy is piecewise constant).
    """
    _check_discounted(mdp)
    tolerance, max_iterations = _check_limits(tolerance, max_iterations)
    with torch.no_grad():
        r = state_action_reward(mdp, reward).detach()
        v0 = torch.zeros(r.shape[:-1], dtype=r.dtype, device=r.device)
        r_by_action = r.transpose(-1, -2).contiguous()
        values, iterations, converged = _iterate_values(
            lambda v: torch.add(r_by_action, mdp.expected_by_action(v), alpha=mdp.discount).amax(-2),
            v0,
            mdp.discount,
            tolerance,
            max_iterations,
        )
        q = r + mdp.discount * mdp.expected(values)
        actions = q.argmax(-1)
        policy = torch.nn.functional.one_hot(actions, mdp.num_actions).to(r.dtype)
    return HardSolution(
        values=values, q_values=q, actions=actions, policy=policy, iterations=iterations, converged=converged
    )


def policy_evaluation(
    mdp: TabularMDP,
    reward: Tensor,
    policy: Tensor,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> Tensor:
    """The discounted value ``V^pi = (I - gamma P_pi)^-1 r_pi`` of a stationary policy.

    Args:
        mdp: The MDP (``discount < 1``).
        reward: ``... x S`` or ``... x S x A`` rewards.
        policy: ``... x S x A`` action probabilities (rows sum to one).
        tolerance: Guaranteed sup-norm error.
        max_iterations: A bound on sweeps.

    Returns:
        ``... x S`` values, differentiable in ``reward`` and ``policy`` (implicitly).
    """
    _check_discounted(mdp)
    tolerance, max_iterations = _check_limits(tolerance, max_iterations)
    policy = check_policy(mdp, policy)
    r = state_action_reward(mdp, reward)
    r_pi = (policy * r).sum(-1)
    batch = torch.broadcast_shapes(policy.shape[:-2], r_pi.shape[:-1])
    policy = policy.expand(*batch, mdp.num_states, mdp.num_actions)
    r_pi = r_pi.expand(*batch, mdp.num_states)
    return _ValueSolve.apply(policy, r_pi, mdp, tolerance, max_iterations)


def state_visitation(
    mdp: TabularMDP,
    policy: Tensor,
    *,
    initial: Tensor | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> Tensor:
    """Expected discounted state visitation ``D = (I - gamma P_pi^T)^-1 d_0``.

    ``D(s) = sum_t gamma^t P(s_t = s)``; it sums to ``sum(d_0) / (1 - gamma)``. The toolkit's
    ``linearmdpfrequency``.

    Args:
        mdp: The MDP (``discount < 1``).
        policy: ``... x S x A`` action probabilities.
        initial: ``... x S`` start weights ``d_0``; the MDP's initial distribution by default.
            Any signed weights are allowed (MaxEnt IRL passes ``mu_s - gamma P^T mu_sa``).
        tolerance: Bound on the 1-norm error relative to ``||d_0||_1 / (1 - gamma)``.
        max_iterations: A bound on sweeps.

    Returns:
        ``... x S`` visitation, differentiable in ``policy`` and ``initial`` (implicitly).
    """
    _check_discounted(mdp)
    tolerance, max_iterations = _check_limits(tolerance, max_iterations)
    policy = check_policy(mdp, policy)
    b = mdp.initial if initial is None else _check_start(mdp, initial)
    batch = torch.broadcast_shapes(policy.shape[:-2], b.shape[:-1])
    policy = policy.expand(*batch, mdp.num_states, mdp.num_actions)
    b = b.expand(*batch, mdp.num_states)
    return _FlowSolve.apply(policy, b, mdp, tolerance, max_iterations)


def _iterate_values(sweep, v: Tensor, discount: float, tolerance: float, max_iterations: int, *, accelerate=True):
    """Iterate a monotone ``gamma``-contraction with MacQueen's midpoint step (see module doc).

    ``accelerate=False`` iterates plainly (each step a pure sweep, as unrolled autograd
    wants) and stops on the contraction bound ``gamma / (1 - gamma) max |delta|``.
    """
    c = discount / (1.0 - discount)
    iterations = 0
    converged = False
    previous: float | None = None
    gap = 1
    while iterations < max_iterations:
        # Checks cost as much as a sweep at small sizes: between checks run the sweeps the
        # observed rate says are still needed (the bound is checked, never assumed).
        for _ in range(min(gap, max_iterations - iterations) - 1):
            v = sweep(v)
            iterations += 1
        w = sweep(v)
        delta = w - v
        iterations += 1
        if accelerate:
            lo, hi = torch.aminmax(delta, dim=-1, keepdim=True)
            half_width = c * 0.5 * float((hi - lo).max().detach())
            v = torch.add(w, lo + hi, alpha=c * 0.5)
        else:
            v = w
            half_width = c * float(delta.abs().max().detach())
        if not math.isfinite(half_width):
            break
        # Rounding bounds what can be certified: a few ulps of the largest value, times c.
        floor = 16.0 * c * torch.finfo(w.dtype).eps * float(w.abs().max().detach())
        if half_width <= max(tolerance, floor):
            converged = True
            break
        gap = _next_gap(previous, half_width, gap, max(tolerance, floor))
        previous = half_width
    if not converged:
        warnings.warn(
            f"value iteration did not reach tolerance {tolerance:g} in {iterations} sweeps",
            RuntimeWarning,
            stacklevel=3,
        )
    return v, iterations, converged


def _next_gap(previous: float | None, current: float, gap: int, tolerance: float) -> int:
    """Sweeps until the next convergence check, from the rate seen over the last ``gap``."""
    if previous is None or not 0.0 < current < previous:
        return 1
    rate = (current / previous) ** (1.0 / gap)
    needed = math.log(tolerance / current) / math.log(rate) if rate < 1.0 else 1.0
    return int(min(max(needed * 0.9, 1.0), 32.0))


def _policy_expected(mdp: TabularMDP, policy_by_action: Tensor, x: Tensor, *, scratch: Tensor | None = None) -> Tensor:
    """``P_pi x``: ``sum_a pi(a | s) E[x(s') | s, a]``, the policy given as ``... x A x S``; one
    ``x`` (``S``) is multiplied in a contiguous ``A x S`` ``scratch`` when one is given."""
    if scratch is not None and x.dim() == 1 and x.is_contiguous():
        return mdp.expected_by_action(x, out=scratch).mul_(policy_by_action).sum(-2)
    return (policy_by_action * mdp.expected_by_action(x)).sum(-2)


def _policy_pushforward(mdp: TabularMDP, policy_by_action: Tensor, x: Tensor, *, scratch: Tensor) -> Tensor:
    """``P_pi^T x``: ``sum_{s,a} x(s) pi(a | s) P(s' | s, a)``, the weights formed in ``scratch``
    (``... x A x S``, the policy's shape)."""
    weights = torch.mul(policy_by_action, x.unsqueeze(-2), out=scratch)
    if weights.dim() == 2:
        return mdp.pushforward_by_action(weights, out=x.new_empty(mdp.num_states))
    return mdp.pushforward_by_action(weights)


def _solve_values(
    mdp: TabularMDP, policy: Tensor, b: Tensor, tolerance: float, max_iterations: int, *, relative: bool
) -> Tensor:
    """``x = (I - gamma P_pi)^-1 b`` by MacQueen-accelerated iteration; the sup-norm tolerance is
    absolute, or relative to ``||b||_inf / (1 - gamma)`` (for adjoints, whose scale is arbitrary)."""
    scale = max(float(b.abs().max()) / (1.0 - mdp.discount), 1e-300) if relative else 1.0
    policy_by_action = policy.transpose(-1, -2).contiguous()
    scratch = torch.empty_like(policy_by_action) if policy_by_action.dim() == 2 else None
    x, _, _ = _iterate_values(
        lambda v: torch.add(b, _policy_expected(mdp, policy_by_action, v, scratch=scratch), alpha=mdp.discount),
        torch.zeros_like(b),
        mdp.discount,
        tolerance * scale,
        max_iterations,
    )
    return x


def _solve_flow(mdp: TabularMDP, policy: Tensor, b: Tensor, tolerance: float, max_iterations: int) -> Tensor:
    """``x = (I - gamma P_pi^T)^-1 b`` by iterating ``x = b + gamma P_pi^T x`` from ``b / (1 - gamma)``.

    Stops when the guaranteed bound ``||x* - x||_1 <= gamma / (1 - gamma) ||x_new - x_old||_1`` is
    below ``tolerance * ||b||_1 / (1 - gamma)`` for every batch entry.
    """
    gamma = mdp.discount
    policy_by_action = policy.transpose(-1, -2).contiguous()
    x = b / (1.0 - gamma)
    scale = (b.abs().sum(-1) / (1.0 - gamma)).clamp_min(1e-300)
    c = gamma / (1.0 - gamma)
    iterations = 0
    previous: float | None = None
    gap = 1
    scratch = torch.empty_like(policy_by_action)
    while iterations < max_iterations:
        for _ in range(min(gap, max_iterations - iterations) - 1):
            x = _policy_pushforward(mdp, policy_by_action, x, scratch=scratch).mul_(gamma).add_(b)
            iterations += 1
        y = _policy_pushforward(mdp, policy_by_action, x, scratch=scratch).mul_(gamma).add_(b)
        iterations += 1
        ratio = c * (y - x).abs().sum(-1) / (tolerance * scale)
        x = y
        worst = float(ratio.max())
        if worst <= 1.0:
            return x
        if not math.isfinite(worst):
            break
        gap = _next_gap(previous, worst, gap, 1.0)
        previous = worst
    warnings.warn(
        f"visitation solve did not reach tolerance {tolerance:g} in {iterations} sweeps", RuntimeWarning, stacklevel=3
    )
    return x


class _SoftFixedPoint(torch.autograd.Function):
    """``V*(r)``, the soft Bellman fixed point, with the implicit-function gradient.

    At the fixed point ``dV = pi (dr + gamma P dV)``, so ``dV = (I - gamma P_pi)^-1 (pi . dr)``
    and the vector-Jacobian product is ``grad_r(s, a) = pi(a | s) lambda(s)`` with
    ``lambda = (I - gamma P_pi^T)^-1 grad_V``: one flow solve.
    """

    @staticmethod
    def forward(ctx, r, v0, mdp, tolerance, max_iterations, stats):  # type: ignore[override]
        with torch.no_grad():
            r_by_action = r.transpose(-1, -2)  # a state reward stays stride 0 over actions (_SoftBackup)
            backup, q = _SoftBackup(mdp, r_by_action), torch.empty_like(r_by_action)
            values, iterations, converged = _iterate_values(
                lambda v: backup(v, q, torch.empty_like(v), normalize=False),
                v0,
                mdp.discount,
                tolerance,
                max_iterations,
            )
        stats["iterations"], stats["converged"] = iterations, converged
        ctx.save_for_backward(r, values)
        ctx.mdp, ctx.tolerance, ctx.max_iterations = mdp, tolerance, max_iterations
        return values

    @staticmethod
    def backward(ctx, grad_values):  # type: ignore[override]
        r, values = ctx.saved_tensors
        mdp = ctx.mdp
        with torch.no_grad():
            q = r + mdp.discount * mdp.expected(values)
            policy = torch.softmax(q, -1)
            adjoint = _solve_flow(mdp, policy, grad_values, ctx.tolerance, ctx.max_iterations)
            grad_r = policy * adjoint.unsqueeze(-1)
        return grad_r, None, None, None, None, None


class _ValueSolve(torch.autograd.Function):
    """``x = (I - gamma P_pi)^-1 b`` with implicit gradients in ``pi`` and ``b``."""

    @staticmethod
    def forward(ctx, policy, b, mdp, tolerance, max_iterations):  # type: ignore[override]
        with torch.no_grad():
            x = _solve_values(mdp, policy, b, tolerance, max_iterations, relative=False)
        ctx.save_for_backward(policy, x)
        ctx.mdp, ctx.tolerance, ctx.max_iterations = mdp, tolerance, max_iterations
        return x

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        policy, x = ctx.saved_tensors
        mdp = ctx.mdp
        with torch.no_grad():
            mu = _solve_flow(mdp, policy, grad, ctx.tolerance, ctx.max_iterations)
            grad_policy = mdp.discount * mu.unsqueeze(-1) * mdp.expected(x)
        return grad_policy, mu, None, None, None


class _FlowSolve(torch.autograd.Function):
    """``x = (I - gamma P_pi^T)^-1 b`` with implicit gradients in ``pi`` and ``b``."""

    @staticmethod
    def forward(ctx, policy, b, mdp, tolerance, max_iterations):  # type: ignore[override]
        with torch.no_grad():
            x = _solve_flow(mdp, policy, b, tolerance, max_iterations)
        ctx.save_for_backward(policy, x)
        ctx.mdp, ctx.tolerance, ctx.max_iterations = mdp, tolerance, max_iterations
        return x

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        policy, x = ctx.saved_tensors
        mdp = ctx.mdp
        with torch.no_grad():
            lam = _solve_values(mdp, policy, grad, ctx.tolerance, ctx.max_iterations, relative=True)
            grad_policy = mdp.discount * x.unsqueeze(-1) * mdp.expected(lam)
        return grad_policy, lam, None, None, None

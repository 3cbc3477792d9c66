"""Soft and hard value iteration, policy evaluation and state visitation on a ``TabularMDP``.

Soft value iteration (Ziebart 2010, eqs. 9.1-9.3; Levine et al. 2011, the "linear MDP"):

    Q(s, a) = r(s, a) + gamma sum_s' P(s' | s, a) V(s'),   V(s) = log sum_a exp Q(s, a),
    pi(a | s) = exp(Q(s, a) - V(s)).

Everything is batched over leading dimensions of the reward (or policy) and differentiable.
Rewards are ``... x S`` (a reward per state, as in MaxEnt IRL and GPIRL) or ``... x S x A``;
the shape decides (``... x S x A`` wins when both fit, which can only happen when ``S == A``).

Discounted infinite-horizon solves iterate to a tolerance and differentiate *implicitly*:
the backward pass solves one linear system with the policy's transition matrix at the
fixed point instead of backpropagating through hundreds of unrolled sweeps, which gives the
same gradient at a fraction of the time and memory. Finite-horizon solves run their
``horizon`` sweeps into one preallocated array and differentiate by the adjoint recursion
of the same sweeps (first derivatives only), instead of keeping an autograd graph per sweep.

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
from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._checks import as_int, as_real, as_tensor, check_finite, check_like
from rewardgp.irl.mdp import TabularMDP

DEFAULT_TOLERANCE = 1e-8
DEFAULT_MAX_ITERATIONS = 100_000
#: How far apart (as a share of ``-log tiny``: 354 in float64, 44 in float32) the discounted next
#: values may lie for one shift to serve every state of a soft backup (see :class:`_SoftBackup`).
_SHIFT_RANGE = 0.5


@dataclass(frozen=True)
class SoftSolution:
    """The soft-optimal solution for a reward (discounted, infinite horizon).

    Attributes:
        values: ``... x S`` soft values ``V``.
        q_values: ``... x S x A`` soft action values ``Q``.
        log_policy: ``... x S x A`` ``log pi(a | s) = Q(s, a) - V(s)``, normalised.
        iterations: Sweeps the forward iteration took.
        converged: Whether the guaranteed error fell below the tolerance.
    """

    values: Tensor
    q_values: Tensor
    log_policy: Tensor
    iterations: int
    converged: bool

    @property
    def policy(self) -> Tensor:
        """``... x S x A`` action probabilities ``pi(a | s)``."""
        return self.log_policy.exp()


@dataclass(frozen=True)
class FiniteSoftSolution:
    """The soft-optimal solution over a finite horizon ``T`` (time-varying policy).

    Attributes:
        values: ``... x T x S`` soft values ``V_t``, ``t = 0..T-1`` (``V_T = 0``).
        log_policy: ``... x T x S x A`` ``log pi_t(a | s) = Q_t(s, a) - V_t(s)``, a strided view
            of action-major memory (``... x T x A x S``), the layout the visitation pass reads.
    """

    values: Tensor
    log_policy: Tensor

    @property
    def q_values(self) -> Tensor:
        """``... x T x S x A`` soft action values ``Q_t = log pi_t + V_t``, computed on request."""
        return self.log_policy + self.values.unsqueeze(-1)

    @property
    def policy(self) -> Tensor:
        """``... x T x S x A`` action probabilities ``pi_t(a | s)``."""
        return self.log_policy.exp()


@dataclass(frozen=True)
class HardSolution:
    """The optimal (greedy) solution for a reward from hard value iteration.

    Attributes:
        values: ``... x S`` optimal values ``V*``.
        q_values: ``... x S x A``.
        actions: ``... x S`` greedy actions (lowest index among ties).
        policy: ``... x S x A`` the greedy policy as one-hot rows.
        iterations: Sweeps taken.
        converged: Whether the guaranteed error fell below the tolerance.
    """

    values: Tensor
    q_values: Tensor
    actions: Tensor
    policy: Tensor
    iterations: int
    converged: bool


def state_action_reward(mdp: TabularMDP, reward: Tensor, *, name: str = "reward") -> Tensor:
    """``reward`` as ``... x S x A``: a state reward ``... x S`` is repeated over actions.

    Non-finite rewards are refused whether or not they require grad (the check reads the
    detached values once per call: one pass over the reward, not one per sweep).

    Args:
        mdp: The MDP whose dtype and device the reward must have.
        reward: ``... x S`` or ``... x S x A`` rewards.
        name: The argument's name, used in error messages.
    """
    reward = as_tensor(name, reward)
    if reward.dtype != mdp.dtype or reward.device != mdp.device:
        raise ValueError(
            f"{name} must have the MDP's dtype and device ({mdp.dtype}, {mdp.device}); "
            f"got {reward.dtype}, {reward.device}"
        )
    if reward.dim() >= 2 and tuple(reward.shape[-2:]) == (mdp.num_states, mdp.num_actions):
        out = reward
    elif reward.dim() >= 1 and reward.shape[-1] == mdp.num_states:
        out = reward.unsqueeze(-1).expand(*reward.shape, mdp.num_actions)
    else:
        raise ValueError(
            f"{name} must have shape ... x S or ... x S x A with S = {mdp.num_states}, A = {mdp.num_actions}; "
            f"got {tuple(reward.shape)}"
        )
    check_finite(name, reward.detach())
    return out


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


def soft_value_iteration_finite(mdp: TabularMDP, reward: Tensor, *, horizon: int) -> FiniteSoftSolution:
    """Soft value iteration over ``horizon`` steps (``V_T = 0``), any discount in ``[0, 1]``.

    The recurrence of imitation's ``mce_partition_fh``: ``Q_t = r + gamma P V_{t+1}``,
    ``V_t = logsumexp_a Q_t``. Each sweep writes its ``Q_t - V_t`` in place into one
    preallocated ``... x T x A x S`` array, and the gradient is the adjoint recursion run
    forward in time (see :class:`_FiniteSoftSweeps`), so neither direction keeps per-step
    temporaries alive.
    """
    horizon = _check_horizon(horizon)
    r = state_action_reward(mdp, reward).transpose(-1, -2)  # action-major: ... x A x S
    log_policy, values = _FiniteSoftSweeps.apply(r, mdp, horizon)
    return FiniteSoftSolution(values=values, log_policy=log_policy.transpose(-1, -2))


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


def policy_evaluation_finite(mdp: TabularMDP, reward: Tensor, policy: Tensor, *, horizon: int) -> Tensor:
    """Finite-horizon values ``V_t = r_pi_t + gamma P_pi_t V_{t+1}``, ``V_T = 0``.

    Args:
        policy: ``... x T x S x A`` (time-varying) or ``... x S x A`` (the same at every step).

    Returns:
        ``... x T x S`` values.
    """
    horizon = _check_horizon(horizon)
    policy = _policy_per_step(mdp, policy, horizon)
    r = state_action_reward(mdp, reward)
    value = torch.zeros(r.shape[:-1], dtype=r.dtype, device=r.device)
    out = []
    for t in reversed(range(horizon)):
        q = r + mdp.discount * mdp.expected(value)
        value = (policy[..., t, :, :] * q).sum(-1)
        out.append(value)
    return torch.stack(out[::-1], dim=-2)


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


def state_visitation_finite(
    mdp: TabularMDP, policy: Tensor | FiniteSoftSolution, *, horizon: int, initial: Tensor | None = None
) -> Tensor:
    """State distributions ``D_t(s) = P(s_t = s)`` for ``t = 0..T-1`` under a policy.

    ``D_0 = d_0``, ``D_{t+1}(s') = sum_{s,a} D_t(s) pi_t(a | s) P(s' | s, a)``; each row sums to
    ``sum(d_0)``, so the whole sums to ``T`` for a distribution ``d_0``. Discounted visitation
    is ``sum_t gamma^t D_t``. Differentiable in ``policy`` and ``initial`` (see :class:`_FiniteFlow`).

    Args:
        policy: ``... x T x S x A`` or ``... x S x A`` (stationary) action probabilities, or the
            :class:`FiniteSoftSolution` of this horizon they come from. Given the solution, each
            step's probabilities are exponentiated from its log-policy as the pass reaches them, so
            the ``T x S x A`` array of probabilities is never built (and never checked: the solver
            normalised it); gradients then flow to the solution's log-policy. At 4,096 states a
            soft value iteration plus visitation pass takes 14 ms this way, 21 ms passing ``.policy``.
        horizon: ``T``.
        initial: ``... x S`` start weights; the MDP's initial distribution by default.

    Returns:
        ``... x T x S``.
    """
    horizon = _check_horizon(horizon)
    if isinstance(policy, FiniteSoftSolution):
        steps = policy.log_policy
        if steps.dim() < 3 or tuple(steps.shape[-3:]) != (horizon, mdp.num_states, mdp.num_actions):
            raise ValueError(
                f"the solution's log-policy must have shape ... x T x S x A = ... x {horizon} x {mdp.num_states} x "
                f"{mdp.num_actions}; got {tuple(steps.shape)}"
            )
        check_like("the solution's log-policy", steps, mdp.probabilities, "the MDP")
        log_space = True
    else:
        steps, log_space = _policy_per_step(mdp, policy, horizon), False
    d = mdp.initial if initial is None else _check_start(mdp, initial)
    batch = torch.broadcast_shapes(steps.shape[:-3], d.shape[:-1])
    by_action = steps.transpose(-1, -2).expand(*batch, horizon, mdp.num_actions, mdp.num_states)
    return _FiniteFlow.apply(by_action, d.expand(*batch, mdp.num_states), mdp, log_space)


def check_policy(mdp: TabularMDP, policy: Tensor) -> Tensor:
    """Validate ``... x S x A`` action probabilities (non-negative rows summing to one).

    A row may be off 1 by ``sqrt(eps)`` of the MDP's dtype (1.5e-8 in float64, 3.5e-4 in
    float32). A policy computed as ``exp(Q - V)`` carries the rounding of ``V``, about
    ``eps |V|``, in every row's sum, so a tolerance of a few ulps would refuse a correct
    policy whenever values are large (``|V|`` of 300 leaves 1.5e-5 in float32); ``sqrt(eps)``
    accepts ``|V|`` up to ``1 / sqrt(eps)`` and still refuses any table that is not a policy.
    The solvers' own policies are normalised to a few ulps whatever ``|V|``.
    """
    policy = as_tensor("policy", policy)
    if policy.dim() < 2 or tuple(policy.shape[-2:]) != (mdp.num_states, mdp.num_actions):
        raise ValueError(
            f"policy must have shape ... x S x A = ... x {mdp.num_states} x {mdp.num_actions}; "
            f"got {tuple(policy.shape)}"
        )
    if policy.dtype != mdp.dtype or policy.device != mdp.device:
        raise ValueError(
            f"policy must have the MDP's dtype and device ({mdp.dtype}, {mdp.device}); "
            f"got {policy.dtype}, {policy.device}"
        )
    with torch.no_grad():
        # Two passes over the policy: a non-finite entry makes its row's sum non-finite (and
        # aminmax propagates it). No temporaries the size of the rows: fresh memory is paid
        # for in page faults, which cost as much as the reductions themselves.
        rows = policy.sum(-1)
        lo, hi = torch.aminmax(rows)
        slack = math.sqrt(torch.finfo(policy.dtype).eps)
        if not float(torch.maximum(hi - 1, 1 - lo)) <= slack:
            check_finite("policy", policy)
            bad = (rows - 1).abs() > slack
            index = tuple(int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"policy rows must sum to 1 (within {slack:.1e} for {policy.dtype}); the row at {index} sums to "
                f"{rows[index].item()} (a policy rounded in a coarser dtype can be renormalised: "
                f"policy / policy.sum(-1, keepdim=True))"
            )
        # amin, not min: min reduces a permuted view (the solvers' action-major policies) 3-5x slower.
        if float(policy.amin()) < 0:
            raise ValueError(f"policy must be non-negative; got {float(policy.amin())}")
    return policy


# --- iterations -----------------------------------------------------------------------------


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


def _log_normalize(q_by_action: Tensor) -> Tensor:
    """``log pi = Q - logsumexp_a Q`` for action-major ``... x A x S`` action values.

    Computed as ``(Q - max) - log sum exp(Q - max)``: ``Q - logsumexp(Q)`` would round the
    log-sum-exp to an ulp of ``|V|`` first, and ``exp(log pi)`` would sum to ``1 +- eps |V|``
    (1.5e-5 in float32 at ``|V| = 300``), which no rounding tolerance can tell from an
    unnormalised policy. The shift is a constant of the formula, so it carries no gradient.
    """
    shifted = q_by_action - q_by_action.amax(-2, keepdim=True).detach()
    return shifted - shifted.exp().sum(-2, keepdim=True).log()


class _SoftBackup:
    """One soft Bellman backup into given memory, action-major, with its scratch allocated once.

    ``Q = r + gamma E V'``, ``V = logsumexp_a Q``, and ``Q - V`` left where ``Q`` was (see
    :func:`_log_normalize` for why the shift and the log-sum are taken off separately). For one
    reward (no batch) the product writes straight into ``Q`` (:meth:`TabularMDP.expected_by_action`
    with ``out``) and every later step works in place: a sweep allocates nothing.

    A reward per state (``S``, repeated over actions) cancels from the policy,
    ``log pi(a | s) = gamma E V'(s, a) - logsumexp_a gamma E V'(s, .)``, and the shift that keeps
    ``exp`` in range need not be each state's maximum: any ``c >= max gamma V'`` with
    ``gamma (max V' - min V') <= `` :data:`_SHIFT_RANGE` of the dtype keeps every state's sum of
    ``exp(gamma E V' - c)`` between ``sqrt(tiny)`` and ``A``, so its logarithm loses nothing. The
    shift then goes into the product (``E (gamma V' - c) = gamma E V' - c``, rows summing to 1),
    which saves the reward's add and the maximum over actions: two of the sweep's passes over
    ``A x S``. Otherwise (rewards per state-action, a batch, or values spread wider) each state
    is shifted by its own maximum.

    The range of ``V'`` is read off the values only when the bounds carried from the last backup
    no longer certify it: ``V(s) = r(s) + gamma E V'`` plus a log-sum in ``[0, log A]``, so
    ``min V >= min r + gamma min V'`` and ``max V <= max r + gamma max V' + log A``. A finite
    recursion then reads its values once in dozens of steps (each read is a device sync).
    """

    def __init__(self, mdp: TabularMDP, r_by_action: Tensor) -> None:
        self.mdp, self.r = mdp, r_by_action
        self.single = r_by_action.dim() == 2
        # A state reward arrives expanded over actions (stride 0, see state_action_reward).
        self.state_reward = r_by_action[0] if self.single and r_by_action.stride(0) == 0 else None
        self.limit = _SHIFT_RANGE * -math.log(torch.finfo(r_by_action.dtype).tiny)
        stats = (*r_by_action.shape[:-2], 1, mdp.num_states)
        self.exp_q = r_by_action.new_empty(r_by_action.shape)
        self.shift, self.log_total = r_by_action.new_empty(stats), r_by_action.new_empty(stats)
        self.scaled = r_by_action.new_empty(mdp.num_states) if self.single else None
        if self.state_reward is not None:
            self.reward_range = tuple(float(x) for x in torch.aminmax(self.state_reward))
        self.last: Tensor | None = None  # the values the last backup wrote, and bounds on them
        self.bounds = (0.0, 0.0)

    def __call__(self, next_values: Tensor | None, q: Tensor, values: Tensor, *, normalize: bool = True) -> Tensor:
        """Write ``Q - V`` (or ``Q`` less a shift, without ``normalize``) into ``q`` (``... x A x S``)
        and ``V`` into ``values`` (``... x S``); ``next_values`` ``None`` means ``V' = 0``. Returns ``values``."""
        mdp, gamma = self.mdp, self.mdp.discount
        fits = self.single and q.is_contiguous() and (next_values is None or next_values.is_contiguous())
        if fits and self.state_reward is not None:
            if next_values is None:
                low = high = 0.0
            elif next_values is self.last and gamma * (self.bounds[1] - self.bounds[0]) <= self.limit:
                low, high = self.bounds
            else:
                low, high = (float(x) for x in torch.aminmax(next_values))
            if gamma * (high - low) <= self.limit:
                self.last = values
                self.bounds = (
                    self.reward_range[0] + gamma * low,
                    self.reward_range[1] + gamma * high + math.log(mdp.num_actions),
                )
                return self._state_reward_backup(next_values, gamma * high, q, values, normalize=normalize)
        self.last = None
        if next_values is None:
            q.copy_(self.r)
        elif fits:
            scaled = next_values if gamma == 1.0 else torch.mul(next_values, gamma, out=self.scaled)
            mdp.expected_by_action(scaled, out=q).add_(self.r)
        else:
            torch.add(self.r, mdp.expected_by_action(next_values), alpha=gamma, out=q)
        torch.amax(q, -2, keepdim=True, out=self.shift)
        q.sub_(self.shift)
        torch.sum(torch.exp(q, out=self.exp_q), -2, keepdim=True, out=self.log_total).log_()
        if normalize:
            q.sub_(self.log_total)
        return torch.add(self.shift.squeeze(-2), self.log_total.squeeze(-2), out=values)

    def _state_reward_backup(
        self, next_values: Tensor | None, shift: float, q: Tensor, values: Tensor, *, normalize: bool
    ) -> Tensor:
        """The backup for a reward per state with one shift ``c = max gamma V'`` for all states."""
        if next_values is None:
            q.zero_()
        else:
            scaled = torch.mul(next_values, self.mdp.discount, out=self.scaled).sub_(shift)
            self.mdp.expected_by_action(scaled, out=q)
        log_total = torch.sum(torch.exp(q, out=self.exp_q), -2, keepdim=True, out=self.log_total).log_()
        if normalize:
            q.sub_(log_total)
        return torch.add(log_total.squeeze(-2), self.state_reward, out=values).add_(shift)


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


class _FiniteSoftSweeps(torch.autograd.Function):
    """Finite-horizon soft value iteration, action-major, with its adjoint recursion.

    Forward, ``t = T-1..0``: ``Q_t = r + gamma E V_{t+1}``, ``V_t = logsumexp_a Q_t``,
    ``L_t = Q_t - V_t``. Backward, ``t = 0..T-1``: the adjoint of ``V_t`` collects its output
    gradient, ``-sum_a`` of ``L_t``'s and ``gamma E^T`` of ``Q_{t-1}``'s (``V_t`` enters ``Q_{t-1}``);
    the adjoint of ``Q_t`` is ``dL_t + pi_t * dV_t``; the reward's gradient sums those over ``t``.
    """

    @staticmethod
    def forward(ctx, r, mdp, horizon):  # type: ignore[override]
        with torch.no_grad():
            batch, (num_actions, num_states) = r.shape[:-2], r.shape[-2:]
            log_policy = r.new_empty(*batch, horizon, num_actions, num_states)
            values = r.new_empty(*batch, horizon, num_states)
            steps, step_values = log_policy.unbind(-3), values.unbind(-2)
            backup = _SoftBackup(mdp, r)
            for t in reversed(range(horizon)):
                backup(None if t == horizon - 1 else step_values[t + 1], steps[t], step_values[t])  # V_T = 0
        ctx.save_for_backward(log_policy)
        ctx.mdp = mdp
        return log_policy, values

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_log_policy, grad_values):  # type: ignore[override]
        (log_policy,) = ctx.saved_tensors
        mdp = ctx.mdp
        horizon = log_policy.shape[-3]
        step_shape = log_policy.shape[:-3] + log_policy.shape[-2:]
        grad_r = log_policy.new_zeros(step_shape)
        pi, g_q, g_value = log_policy.new_empty(step_shape), log_policy.new_empty(step_shape), None
        single = log_policy.dim() == 3
        carry = log_policy.new_empty(log_policy.shape[-1]) if single else None
        for t in range(horizon):
            g_log_policy = grad_log_policy[..., t, :, :]
            g_value = torch.sub(grad_values[..., t, :], g_log_policy.sum(-2), out=g_value)
            if t > 0:
                g_value.add_(carry)
            torch.addcmul(g_log_policy, torch.exp(log_policy[..., t, :, :], out=pi), g_value.unsqueeze(-2), out=g_q)
            grad_r += g_q
            if t + 1 < horizon:
                if single:
                    mdp.pushforward_by_action(g_q, out=carry).mul_(mdp.discount)
                else:
                    carry = mdp.discount * mdp.pushforward_by_action(g_q)
        return grad_r, None, None


class _FiniteFlow(torch.autograd.Function):
    """``D_0 = d_0``, ``D_{t+1} = E^T (pi_t * D_t)`` for an action-major policy ``... x T x A x S``,
    with its adjoint: ``lambda_{T-1} = dD_{T-1}``, ``u = E lambda_{t+1}``, ``dpi_t = D_t u``,
    ``lambda_t = dD_t + sum_a pi_t u``, ``dd_0 = lambda_0``. With ``log_space`` the policy is
    given as ``log pi`` (exponentiated a step at a time) and its gradient is ``pi_t D_t u``."""

    @staticmethod
    def forward(ctx, policy, initial, mdp, log_space):  # type: ignore[override]
        with torch.no_grad():
            horizon = policy.shape[-3]
            out = initial.new_empty(*initial.shape[:-1], horizon, initial.shape[-1])
            steps, policies = out.unbind(-2), policy.unbind(-3)
            steps[0].copy_(initial)
            weights = policy.new_empty(policy.shape[:-3] + policy.shape[-2:])
            single = weights.dim() == 2
            for t in range(horizon - 1):
                if log_space:
                    torch.exp(policies[t], out=weights).mul_(steps[t].unsqueeze(-2))
                else:
                    torch.mul(policies[t], steps[t].unsqueeze(-2), out=weights)
                if single:  # the product writes the next row itself
                    mdp.pushforward_by_action(weights, out=steps[t + 1])
                else:
                    steps[t + 1].copy_(mdp.pushforward_by_action(weights))
        ctx.save_for_backward(policy, out)
        ctx.mdp, ctx.log_space = mdp, log_space
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # type: ignore[override]
        policy, visits = ctx.saved_tensors
        mdp = ctx.mdp
        horizon = policy.shape[-3]
        grad_policy = torch.zeros_like(policy, memory_format=torch.contiguous_format)
        step_shape = policy.shape[:-3] + policy.shape[-2:]
        single = len(step_shape) == 2
        u, pi_u = policy.new_empty(step_shape), policy.new_empty(step_shape)
        pi = policy.new_empty(step_shape) if ctx.log_space else None
        lam = grad[..., horizon - 1, :]
        for t in reversed(range(horizon - 1)):
            if single and lam.is_contiguous():
                mdp.expected_by_action(lam, out=u)
            else:
                u = mdp.expected_by_action(lam)
            step = torch.exp(policy[..., t, :, :], out=pi) if ctx.log_space else policy[..., t, :, :]
            g = torch.mul(visits[..., t, :].unsqueeze(-2), u, out=grad_policy[..., t, :, :])
            if ctx.log_space:
                g.mul_(step)
            lam = torch.sum(torch.mul(step, u, out=pi_u), -2).add_(grad[..., t, :])
        return grad_policy, lam, None, None


# --- checks ---------------------------------------------------------------------------------


def _check_discounted(mdp: TabularMDP) -> None:
    if not mdp.discount < 1.0:
        raise ValueError(
            f"an infinite-horizon solve needs discount < 1; got {mdp.discount} (use the *_finite functions)"
        )


def _check_horizon(horizon: int) -> int:
    return as_int("horizon", horizon, minimum=1)


def _check_limits(tolerance: float, max_iterations: int) -> tuple[float, int]:
    """The iterative solvers' stopping rule: a positive finite tolerance, at least one sweep."""
    return (
        as_real("tolerance", tolerance, minimum=0.0, exclusive_minimum=True),
        as_int("max_iterations", max_iterations, minimum=1),
    )


def _check_start(mdp: TabularMDP, initial: Tensor) -> Tensor:
    initial = as_tensor("initial", initial)
    if initial.dim() < 1 or initial.shape[-1] != mdp.num_states:
        raise ValueError(f"initial must have shape ... x S with S = {mdp.num_states}; got {tuple(initial.shape)}")
    if initial.dtype != mdp.dtype or initial.device != mdp.device:
        raise ValueError(
            f"initial must have the MDP's dtype and device ({mdp.dtype}, {mdp.device}); "
            f"got {initial.dtype}, {initial.device}"
        )
    check_finite("initial", initial.detach())
    return initial


def _initial_values(mdp: TabularMDP, r: Tensor, initial_values: Tensor | None) -> Tensor:
    shape = r.shape[:-1]
    if initial_values is None:
        return torch.zeros(shape, dtype=r.dtype, device=r.device)
    v0 = as_tensor("initial_values", initial_values).detach()
    if v0.shape[-1:] != shape[-1:] or v0.dtype != r.dtype or v0.device != r.device:
        raise ValueError(
            f"initial_values must have shape {tuple(shape)}, dtype {r.dtype} and device {r.device}; "
            f"got {tuple(v0.shape)}, {v0.dtype}, {v0.device}"
        )
    check_finite("initial_values", v0)
    return v0.expand(shape).clone()


def _policy_per_step(mdp: TabularMDP, policy: Tensor, horizon: int) -> Tensor:
    policy = as_tensor("policy", policy)
    if (
        policy.dim() >= 3
        and policy.shape[-3] == horizon
        and tuple(policy.shape[-2:])
        == (
            mdp.num_states,
            mdp.num_actions,
        )
    ):
        check_policy(mdp, policy)
        return policy
    policy = check_policy(mdp, policy)
    return policy.unsqueeze(-3).expand(*policy.shape[:-2], horizon, mdp.num_states, mdp.num_actions)


__all__ = [
    "FiniteSoftSolution",
    "HardSolution",
    "SoftSolution",
    "check_policy",
    "policy_evaluation",
    "policy_evaluation_finite",
    "soft_value_iteration",
    "soft_value_iteration_finite",
    "state_action_reward",
    "state_visitation",
    "state_visitation_finite",
    "value_iteration",
]

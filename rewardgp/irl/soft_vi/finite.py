"""Finite-horizon solves (any discount in ``[0, 1]``): soft value iteration, policy evaluation, visitation.

The ``horizon`` sweeps run into one preallocated array and are differentiated by the adjoint
recursion of the same sweeps (first derivatives only), instead of keeping an autograd graph per sweep.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rewardgp._checks import check_like
from rewardgp.irl.mdp import TabularMDP
from rewardgp.irl.soft_vi.backup import _SoftBackup
from rewardgp.irl.soft_vi.checks import _check_horizon, _check_start, _policy_per_step, state_action_reward
from rewardgp.irl.soft_vi.solutions import FiniteSoftSolution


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
            normalised it); gradients then flow to the solution's log-policy. It is the faster way
            (``benchmarks/irl_speed.py``, "via pi"; the README's IRL speed section).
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
            torch.mul(step, u, out=pi_u)
            # d/d log pi = D pi u reuses pi u; d/d pi = D u.
            torch.mul(visits[..., t, :].unsqueeze(-2), pi_u if ctx.log_space else u, out=grad_policy[..., t, :, :])
            lam = torch.sum(pi_u, -2).add_(grad[..., t, :])
        return grad_policy, lam, None, None

"""One soft Bellman backup, in place, shared by the discounted and the finite-horizon solvers."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from rewardgp.irl.mdp import TabularMDP

#: How far apart (as a share of ``-log tiny``: 354 in float64, 44 in float32) the discounted next
#: values may lie for one shift to serve every state of a soft backup (see :class:`_SoftBackup`).
_SHIFT_RANGE = 0.5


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

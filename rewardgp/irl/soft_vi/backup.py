"""One soft Bellman backup, in place, shared by the discounted and the finite-horizon solvers."""

from __future__ import annotations

import torch
from torch import Tensor

from rewardgp.irl.mdp import TabularMDP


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

    ``Q = r + gamma E V'``, ``V = logsumexp_a Q``, and ``Q - V`` left where ``Q`` was, each state
    shifted by its own maximum (see :func:`_log_normalize` for why the shift and the log-sum are
    taken off separately: the rows of ``exp(Q - V)`` then sum to 1 within a few ulps whatever ``|V|``).

    For one reward (no batch) the product writes straight into ``Q``
    (:meth:`TabularMDP.expected_by_action` with ``out``) and every later step works in place: a
    sweep allocates nothing. A reward per state (``S``, repeated over actions, which
    :func:`~rewardgp.irl.soft_vi.checks.state_action_reward` gives as a stride-0 view) cancels from
    the policy, ``log pi(a | s) = gamma E V'(s, a) - logsumexp_a gamma E V'(s, .)``, and is added to
    ``V`` alone: one pass over ``A x S`` fewer.
    """

    def __init__(self, mdp: TabularMDP, r_by_action: Tensor) -> None:
        self.mdp, self.r = mdp, r_by_action
        self.single = r_by_action.dim() == 2
        self.state_reward = r_by_action[0] if self.single and r_by_action.stride(0) == 0 else None
        stats = (*r_by_action.shape[:-2], 1, mdp.num_states)
        self.exp_q = r_by_action.new_empty(r_by_action.shape)
        self.shift, self.log_total = r_by_action.new_empty(stats), r_by_action.new_empty(stats)
        self.scaled = r_by_action.new_empty(mdp.num_states) if self.single and mdp.discount != 1.0 else None

    def __call__(self, next_values: Tensor | None, q: Tensor, values: Tensor, *, normalize: bool = True) -> Tensor:
        """Write ``Q - V`` (without ``normalize``: ``Q - max_a Q``, less the state reward) into ``q``
        (``... x A x S``) and ``V`` into ``values`` (``... x S``); ``next_values`` ``None`` means ``V' = 0``.

        Returns:
            ``values``.
        """
        mdp, gamma = self.mdp, self.mdp.discount
        in_place = self.single and q.is_contiguous() and (next_values is None or next_values.is_contiguous())
        state_reward = self.state_reward if in_place else None
        if next_values is None:
            q.zero_() if state_reward is not None else q.copy_(self.r)
        elif in_place:
            scaled = next_values if self.scaled is None else torch.mul(next_values, gamma, out=self.scaled)
            mdp.expected_by_action(scaled, out=q)
            if state_reward is None:
                q.add_(self.r)
        else:
            torch.add(self.r, mdp.expected_by_action(next_values), alpha=gamma, out=q)
        torch.amax(q, -2, keepdim=True, out=self.shift)
        q.sub_(self.shift)
        torch.sum(torch.exp(q, out=self.exp_q), -2, keepdim=True, out=self.log_total).log_()
        if normalize:
            q.sub_(self.log_total)
        torch.add(self.shift.squeeze(-2), self.log_total.squeeze(-2), out=values)
        return values if state_reward is None else values.add_(state_reward)

"""How good a learned reward is: the expected value difference of Levine et al. 2011."""

from __future__ import annotations

import torch
from torch import Tensor

from rewardgp._checks import as_tensor
from rewardgp.irl.mdp import TabularMDP, check_distribution
from rewardgp.irl.soft_vi import policy_evaluation, soft_value_iteration, state_action_reward, value_iteration


def expected_value_difference(
    mdp: TabularMDP,
    true_reward: Tensor,
    learned_reward: Tensor,
    *,
    soft: bool = False,
    initial: Tensor | None = None,
) -> Tensor:
    """EVD: how much true reward is lost by acting optimally for the learned one.

    ``EVD = E_{s0 ~ d0}[V^{pi*}_r(s0) - V^{pi_hat}_r(s0)]``, where ``r`` is the true reward,
    ``pi*`` the optimal policy for ``r`` and ``pi_hat`` the optimal policy for the learned
    reward; both values are under the true reward (Levine et al. 2011, Sec. 6; the toolkit's
    ``valuescore``, which computes ``D_pi^T r`` with uniform start weights, the same number).

    Args:
        mdp: The MDP (``discount < 1``).
        true_reward: ``S`` or ``S x A``.
        learned_reward: ``... x S`` or ``... x S x A``; a batch gives a batch of EVDs.
        soft: Compare the soft-optimal (MaxEnt, "linear MDP") policies instead of the greedy
            ones; the toolkit reports both.
        initial: ``S`` start distribution; uniform over states by default (as the paper),
            whatever the MDP's own initial distribution.

    Returns:
        ``...`` EVDs (non-negative for greedy policies, up to the solver tolerance).
    """
    start = (
        torch.full((mdp.num_states,), 1.0 / mdp.num_states, dtype=mdp.dtype, device=mdp.device)
        if initial is None
        else check_distribution("initial", initial, num_states=mdp.num_states, like=mdp.probabilities)
    )
    with torch.no_grad():
        r_true = state_action_reward(mdp, as_tensor("true_reward", true_reward).detach(), name="true_reward")
        r_learned = state_action_reward(
            mdp, as_tensor("learned_reward", learned_reward).detach(), name="learned_reward"
        )
        if soft:
            best, learned = soft_value_iteration(mdp, r_true).policy, soft_value_iteration(mdp, r_learned).policy
        else:
            best, learned = value_iteration(mdp, r_true).policy, value_iteration(mdp, r_learned).policy
        value_best = policy_evaluation(mdp, r_true, best) @ start
        value_learned = policy_evaluation(mdp, r_true, learned) @ start
    return value_best - value_learned

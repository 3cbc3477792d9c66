"""Soft and hard value iteration, policy evaluation and state visitation on a ``TabularMDP``.

Soft value iteration (Ziebart 2010, eqs. 9.1-9.3; Levine et al. 2011, the "linear MDP"):

    Q(s, a) = r(s, a) + gamma sum_s' P(s' | s, a) V(s'),   V(s) = log sum_a exp Q(s, a),
    pi(a | s) = exp(Q(s, a) - V(s)).

Everything is batched over leading dimensions of the reward (or policy) and differentiable.
Rewards are ``... x S`` (a reward per state, as in MaxEnt IRL and GPIRL) or ``... x S x A``;
the shape decides (``... x S x A`` wins when both fit, which can only happen when ``S == A``).

The parts, in reading order:

- :mod:`~rewardgp.irl.soft_vi.solutions`: what the solvers return.
- :mod:`~rewardgp.irl.soft_vi.checks`: the boundary (rewards, policies, start weights, limits).
- :mod:`~rewardgp.irl.soft_vi.backup`: one soft Bellman backup in place, the sweep both kinds of
  solve repeat (its speed is measured in ``benchmarks/irl_speed.py``; see the README).
- :mod:`~rewardgp.irl.soft_vi.discounted`: infinite-horizon solves to a tolerance, differentiated
  implicitly at the fixed point.
- :mod:`~rewardgp.irl.soft_vi.finite`: finite-horizon solves, differentiated by adjoint recursions.
"""

from rewardgp.irl.soft_vi.checks import check_policy, state_action_reward
from rewardgp.irl.soft_vi.discounted import (
    DEFAULT_MAX_ITERATIONS,
    DEFAULT_TOLERANCE,
    policy_evaluation,
    soft_value_iteration,
    state_visitation,
    value_iteration,
)
from rewardgp.irl.soft_vi.finite import policy_evaluation_finite, soft_value_iteration_finite, state_visitation_finite
from rewardgp.irl.soft_vi.solutions import FiniteSoftSolution, HardSolution, SoftSolution

__all__ = [
    "DEFAULT_MAX_ITERATIONS",
    "DEFAULT_TOLERANCE",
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

"""Continuous inverse optimal control with locally optimal examples (Levine and Koltun 2012).

A demonstration is a start state ``x_0`` and an action sequence ``u = (u_1, ..., u_T)``; the
deterministic dynamics ``x_t = f(x_{t-1}, u_t)`` of a task give the states. The reward is a sum
of per-step terms ``r(x_t, u_t) = psi(z_t) + chi(u_t)``, where ``z_t = phi(x_t)`` are the task's
*reward inputs* (the position on the plane, the end effector of the arm, ...). One module per
step of the method, read in this order:

1. :mod:`~rewardgp.irl.ioc.data`: trajectories, the per-step reward, and what a task provides.
2. :mod:`~rewardgp.irl.ioc.derivatives`: the gradient and Hessian of the summed reward with
   respect to the whole action sequence, ``H = J^T H_x J + H_u`` (eq. 5), ``J = dx/du`` block
   lower triangular and the dynamics' second derivative treated as zero (section 5).
3. :mod:`~rewardgp.irl.ioc.laplace`: the Laplace approximation of the MaxEnt likelihood (eq. 4),
   ``log P(u | r) ~ 1/2 g^T H^-1 g + 1/2 log|-H| - (T d_u / 2) log 2 pi``, in time linear in ``T``.
4. :mod:`~rewardgp.irl.ioc.rewards`: a reward linear in given features (section 4) and the GP
   reward of GPIRL (section 6), both identified up to scale by fixing one control weight.
5. :mod:`~rewardgp.irl.ioc.fit`: the scale profiled out, the dummy feature (section 6) and its
   augmented Lagrangian schedule.

Examples and the reward loss (section 7) are :mod:`rewardgp.irl.trajopt`'s; the tabular baseline
on a discretised task is :func:`rewardgp.irl.maxent.discretized_maxent`. Everything is in torch,
batched over demonstrations; float64 is recommended.
"""

from rewardgp.irl.ioc.data import ControlTask, FeaturedTask, StageReward, Trajectories, TrueRewardTask
from rewardgp.irl.ioc.derivatives import (
    InputDerivatives,
    Linearization,
    StageDerivatives,
    action_gradient,
    chain_rule,
    feature_derivatives,
    grad_and_hessian,
    input_derivatives,
    linearize,
    stage_derivatives,
)
from rewardgp.irl.ioc.fit import AugLagRound, IOCResult, Likelihood, Profile, denoise, find_feasible_dummy, fit
from rewardgp.irl.ioc.laplace import LaplaceTerms, dense_action_hessian, laplace_terms, noisy_laplace_log_likelihood
from rewardgp.irl.ioc.rewards import GPReward, IOCReward, LinearReward, farthest_points

__all__ = [
    "AugLagRound",
    "ControlTask",
    "FeaturedTask",
    "GPReward",
    "IOCResult",
    "IOCReward",
    "InputDerivatives",
    "LaplaceTerms",
    "Likelihood",
    "LinearReward",
    "Linearization",
    "Profile",
    "StageDerivatives",
    "StageReward",
    "Trajectories",
    "TrueRewardTask",
    "action_gradient",
    "chain_rule",
    "denoise",
    "dense_action_hessian",
    "farthest_points",
    "feature_derivatives",
    "find_feasible_dummy",
    "fit",
    "grad_and_hessian",
    "input_derivatives",
    "laplace_terms",
    "linearize",
    "noisy_laplace_log_likelihood",
    "stage_derivatives",
]

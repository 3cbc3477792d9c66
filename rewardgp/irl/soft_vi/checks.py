"""The solvers' boundary: rewards, policies, start weights, horizons and stopping rules checked once."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from rewardgp._checks import as_int, as_real, as_tensor, check_finite
from rewardgp.irl.mdp import TabularMDP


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

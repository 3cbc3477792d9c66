"""Switching from HumanCompatibleAI imitation's tabular MCE IRL: its models, its trajectories, its rows.

seals' tabular environments (``TabularModelPOMDP``: ``transition_matrix``, ``initial_state_dist``,
``observation_matrix``, ``horizon``) become a :class:`TabularModel` in one call
(:meth:`TabularModel.from_env`); imitation's ``Trajectory`` objects become demonstrations with
:meth:`~rewardgp.irl.demonstrations.Demonstration.from_trajectories`; imitation's ``MCEIRL`` is
:func:`~rewardgp.irl.maxent.mce_irl`. Nothing here imports imitation or seals: an environment
is read by its attributes.

The visitation convention. Both libraries solve the same finite-horizon recursion
(imitation's ``mce_partition_fh``, here :func:`~rewardgp.irl.soft_vi.soft_value_iteration_finite`):
``V_T = 0``, ``Q_t = r + gamma P V_{t+1}``, ``V_t = logsumexp_a Q_t``, ``pi_t = exp(Q_t - V_t)``
for ``t = 0..T-1``; ``V``, ``Q`` and ``pi`` agree row for row. The state distributions differ
by one row:

- here (:func:`~rewardgp.irl.soft_vi.state_visitation_finite`), ``T`` rows ``D_0..D_{T-1}``,
  ``D_0 = d_0``, ``D_{t+1} = sum_{s,a} D_t(s) pi_t(a | s) P(. | s, a)``: the states the ``T``
  actions are taken in, each row summing to 1 (the whole to ``T``);
- imitation's ``mce_occupancy_measures``, ``T + 1`` rows ``D_0..D_T``: the same ``T`` rows and
  ``D_T``, the state reached after the last action (the whole sums to ``T + 1``), and
  ``Dcum = sum_{t=0}^{T} gamma^t D_t``.

So imitation's ``D[:T]`` is ours, and its ``Dcum`` is our discounted occupancy
(:func:`~rewardgp.irl.maxent.discounted_occupancy`) plus ``gamma^T D_T``; imitation's
``MCEIRL`` matches that ``T + 1``-row occupancy, counting each demonstrated trajectory's final
observation too, while :func:`~rewardgp.irl.maxent.mce_irl` matches the ``T`` rows. The ``T``
rows are what the dual's gradient is: ``V_T = 0`` puts no reward on ``s_T``, so ``D_T`` enters
neither the value nor the likelihood of any action. For a realisable target the two learners
agree (the reward that generated it matches both); for demonstrations their targets differ by
the final states. :func:`imitation_visitation` gives imitation's ``T + 1`` rows from ours.

Discounting. Both discount the counts by ``gamma^t`` and the values by ``gamma`` per step, with
one difference: imitation 1.0.1's ``mce_occupancy_measures(env, reward=r, discount=gamma)``,
the call its ``MCEIRL`` makes at every step, plans with ``mce_partition_fh(env, reward=r)``,
at discount 1, and discounts only the counts; so its ``MCEIRL(discount=gamma < 1)`` matches the
occupancy of undiscounted planning, and the reward it learns is not one whose
``gamma``-discounted soft-optimal policy reproduces the target. Here the MDP's discount enters
both. At discount 1 (imitation's default) the two learners agree.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from rewardgp._checks import as_int, check_finite
from rewardgp.irl.mdp import TabularMDP
from rewardgp.irl.soft_vi import FiniteSoftSolution, state_visitation_finite


class TabularEnv(Protocol):
    """A tabular model as seals' ``TabularModelPOMDP`` (and ``TabularModelMDP``) carry it.

    Attributes:
        transition_matrix: ``S x A x S`` array, ``[s, a, s'] = P(s' | s, a)`` (float32 in seals).
        initial_state_dist: ``S`` array.
        horizon: Steps per episode, or ``None`` for an infinite horizon.

    ``observation_matrix`` (``S x d``, the observation of each state) is read when present;
    seals' ``TabularModelMDP``, whose observations are the states, has none.
    """

    transition_matrix: np.ndarray
    initial_state_dist: np.ndarray
    horizon: int | None


@dataclass(frozen=True)
class TabularModel:
    """A tabular environment's model, read into rewardgp.

    Attributes:
        mdp: The MDP (sparse transitions, the environment's initial distribution, a discount).
        features: ``S x d`` state features in the MDP's dtype: the environment's observation
            matrix (what imitation's reward network sees), or ``S x S`` one-hot states without one.
        horizon: ``T``, the environment's steps per episode (``None``: infinite).
        reward: ``S`` or ``S x A`` the environment's reward (seals' ``reward_matrix``; an
            ``S x A x S`` one is taken in expectation over ``s'``, which changes no value or
            policy), or ``None`` without one.
    """

    mdp: TabularMDP
    features: Tensor
    horizon: int | None
    reward: Tensor | None

    @classmethod
    def from_env(
        cls,
        env: TabularEnv,
        *,
        discount: float = 1.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> TabularModel:
        """Read a seals-style environment: transitions, initial distribution, features, horizon, reward.

        Float32 matrices are renormalised in ``dtype`` (:meth:`TabularMDP.from_model`).

        Args:
            env: Any object with the :class:`TabularEnv` attributes (a seals environment, not
                wrapped: wrappers hide them).
            discount: ``gamma`` (imitation's ``discount``), 1 by default.
            dtype: The MDP's floating dtype.
            device: Where the MDP lives.
        """
        missing = [name for name in ("transition_matrix", "initial_state_dist") if not hasattr(env, name)]
        if missing:
            raise ValueError(
                f"env must carry a tabular model (seals' TabularModelPOMDP); {type(env).__name__} has no "
                f"{' or '.join(missing)} (a gymnasium wrapper hides them: pass env.unwrapped)"
            )
        mdp = TabularMDP.from_model(
            env.transition_matrix, env.initial_state_dist, discount=discount, dtype=dtype, device=device
        )
        observations = getattr(env, "observation_matrix", None)
        if observations is None:
            features = torch.eye(mdp.num_states, dtype=mdp.dtype, device=mdp.device)
        else:
            features = _array("observation_matrix", observations, mdp, shape=(mdp.num_states, None))
        horizon = getattr(env, "horizon", None)
        horizon = None if horizon is None else as_int("env.horizon", horizon, minimum=1)
        reward = getattr(env, "reward_matrix", None)
        if reward is not None:
            reward = _array("reward_matrix", reward, mdp)
            states, actions = mdp.num_states, mdp.num_actions
            if tuple(reward.shape) == (states, actions, states):
                reward = (mdp.dense() * reward).sum(-1)
            elif tuple(reward.shape) not in ((states,), (states, actions)):
                raise ValueError(
                    f"reward_matrix must have shape S, S x A or S x A x S with S = {states}, A = {actions}; "
                    f"got {tuple(reward.shape)}"
                )
        return cls(mdp=mdp, features=features, horizon=horizon, reward=reward)


def imitation_visitation(
    mdp: TabularMDP, policy: Tensor | FiniteSoftSolution, *, horizon: int, initial: Tensor | None = None
) -> Tensor:
    """The ``(T + 1) x S`` state distributions of imitation's ``mce_occupancy_measures``: ``D_0..D_T``.

    Our ``T`` rows (:func:`~rewardgp.irl.soft_vi.state_visitation_finite`) and one more,
    ``D_T = sum_{s,a} D_{T-1}(s) pi_{T-1}(a | s) P(. | s, a)``, the state after the last action.
    imitation's ``Dcum`` is :func:`~rewardgp.irl.maxent.discounted_occupancy` of all ``T + 1``.

    Args:
        mdp: The MDP.
        policy: ``T x S x A`` (or stationary ``S x A``) action probabilities, or the
            :class:`~rewardgp.irl.soft_vi.FiniteSoftSolution` of this horizon.
        horizon: ``T``.
        initial: ``S`` start weights; the MDP's initial distribution by default.
    """
    horizon = as_int("horizon", horizon, minimum=1)
    rows = state_visitation_finite(mdp, policy, horizon=horizon, initial=initial)
    if isinstance(policy, FiniteSoftSolution):
        last = policy.log_policy[..., -1, :, :].exp()
    else:  # state_visitation_finite has checked it: T x S x A or S x A
        last = policy[..., -1, :, :] if policy.dim() >= 3 and policy.shape[-3] == horizon else policy
    final = mdp.pushforward(rows[..., -1, :].unsqueeze(-1) * last)
    return torch.cat([rows, final.unsqueeze(-2)], dim=-2)


def _array(name: str, value: object, mdp: TabularMDP, *, shape: tuple[int | None, ...] | None = None) -> Tensor:
    """A numeric numpy array or tensor in the MDP's dtype and device, finite, of the given shape."""
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(np.ascontiguousarray(value))
    if not isinstance(value, Tensor) or value.dtype == torch.bool or value.is_complex():
        kind = f"{type(value).__name__} of {value.dtype}" if hasattr(value, "dtype") else type(value).__name__
        raise ValueError(f"{name} must be a real numpy array or tensor; got {kind}")
    value = value.to(dtype=mdp.dtype, device=mdp.device)
    if shape is not None and (
        value.dim() != len(shape)
        or any(want is not None and got != want for got, want in zip(value.shape, shape, strict=False))
    ):
        want = " x ".join("d" if n is None else str(n) for n in shape)
        raise ValueError(f"{name} must have shape {want}; got {tuple(value.shape)}")
    check_finite(name, value)
    return value


__all__ = ["TabularEnv", "TabularModel", "imitation_visitation"]

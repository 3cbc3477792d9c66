"""Demonstrations on a tabular MDP: state-action trajectories, their statistics, sampling."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from rewardgp._checks import as_index_tensor, as_int
from rewardgp.irl.mdp import TabularMDP, check_distribution
from rewardgp.irl.soft_vi import check_policy


class TrajectoryLike(Protocol):
    """One trajectory as imitation's ``imitation.data.types.Trajectory`` holds it.

    Attributes:
        obs: ``T + 1`` observations: the states ``s_0..s_T``, as integers (seals'
            ``ExposePOMDPStateWrapper``) or as one-hot rows ``(T + 1) x S``. ``s_T`` is the state
            after the last action.
        acts: ``T`` integer actions, ``acts[t]`` taken in ``obs[t]``.
    """

    obs: object
    acts: object


@dataclass(frozen=True)
class Demonstration:
    """``N`` demonstrated trajectories of ``T`` steps each.

    Attributes:
        states: ``N x T`` integer tensor, ``states[i, t] = s_it`` (numpy integer arrays and
            nested lists of ints are converted to ``int64``; floats are refused, never rounded).
        actions: ``N x T`` integer tensor, the action taken in ``s_it``.
    """

    states: Tensor
    actions: Tensor

    def __post_init__(self) -> None:
        checked = {}
        for name in ("states", "actions"):
            value = as_index_tensor(name, getattr(self, name))
            if value.dim() != 2:
                raise ValueError(f"{name} must have shape N x T; got {tuple(value.shape)}")
            if (value < 0).any():
                raise ValueError(f"{name} must be non-negative indices; got {int(value.min())}")
            checked[name] = value
        states, actions = checked["states"], checked["actions"]
        if states.shape != actions.shape:
            raise ValueError(
                f"states and actions must have the same shape N x T; got {tuple(states.shape)} and "
                f"{tuple(actions.shape)}"
            )
        if states.device != actions.device:
            raise ValueError(f"states and actions must be on one device; got {states.device} and {actions.device}")
        if states.numel() == 0:
            raise ValueError("a Demonstration needs at least one step")
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "actions", actions)

    @classmethod
    def from_arrays(cls, states: object, actions: object) -> Demonstration:
        """From arrays in either layout: ``states`` with ``T`` columns, or with ``T + 1`` as imitation's.

        imitation stores ``T + 1`` observations per ``T`` actions (the last is the state reached
        after the last action). A demonstration pairs each action with the state it was taken
        in, so that last column is dropped: it enters no likelihood here, and no occupancy
        (see :mod:`rewardgp.irl.imitation_compat` for the visitation convention).

        Args:
            states: ``N x T`` or ``N x (T + 1)`` integer states (numpy, torch or nested lists);
                one trajectory may be given as ``T`` or ``T + 1`` states.
            actions: ``N x T`` integer actions (or ``T`` for one trajectory).
        """
        states = as_index_tensor("states", states)
        actions = as_index_tensor("actions", actions)
        if states.dim() == 1 and actions.dim() == 1:
            states, actions = states.unsqueeze(0), actions.unsqueeze(0)
        if states.dim() != 2 or actions.dim() != 2:
            raise ValueError(
                f"states and actions must have shape N x T (or T for one trajectory); got "
                f"{tuple(states.shape)} and {tuple(actions.shape)}"
            )
        if states.shape[0] == actions.shape[0] and states.shape[1] == actions.shape[1] + 1:
            states = states[:, :-1]
        if states.shape != actions.shape:
            raise ValueError(
                f"states must have T or T + 1 columns for T = {actions.shape[1]} actions, one row per "
                f"trajectory; got states {tuple(states.shape)} and actions {tuple(actions.shape)}"
            )
        return cls(states=states, actions=actions)

    @classmethod
    def from_trajectories(cls, trajectories: Iterable[TrajectoryLike]) -> Demonstration:
        """From imitation's ``Trajectory`` objects (or any with ``obs`` and ``acts``), all of one length.

        Each trajectory's ``T + 1`` observations give its states ``s_0..s_{T-1}`` (its final
        observation, the state after the last action, is dropped as in :meth:`from_arrays`).
        Trajectories of different lengths are refused: a ``Demonstration`` is an ``N x T``
        table; :meth:`from_ragged_trajectories` gives one per length, which
        :func:`rewardgp.irl.maxent.mce_irl` takes together.

        Args:
            trajectories: :class:`TrajectoryLike` objects.
        """
        groups = cls.from_ragged_trajectories(trajectories)
        if len(groups) > 1:
            lengths = ", ".join(str(group.horizon) for group in groups)
            raise ValueError(
                f"trajectories must all have the same number of actions for one N x T Demonstration; got lengths "
                f"{lengths}: use Demonstration.from_ragged_trajectories for one Demonstration per length"
            )
        return groups[0]

    @classmethod
    def from_ragged_trajectories(cls, trajectories: Iterable[TrajectoryLike]) -> tuple[Demonstration, ...]:
        """One ``Demonstration`` per trajectory length, longest first (each ``N_k x T_k``).

        Within a group the trajectories keep their given order. The finite-horizon learner
        :func:`rewardgp.irl.maxent.mce_irl` takes the tuple as it is and estimates the state
        distribution at each step ``t`` from the trajectories that reach ``t``.

        Args:
            trajectories: :class:`TrajectoryLike` objects (obs ``T_i + 1``, acts ``T_i``), ``T_i >= 1``.
        """
        by_length: dict[int, tuple[list[Tensor], list[Tensor]]] = {}
        count = 0
        for index, trajectory in enumerate(trajectories):
            count += 1
            states, actions = _trajectory_arrays(index, trajectory)
            group = by_length.setdefault(actions.shape[0], ([], []))
            group[0].append(states)
            group[1].append(actions)
        if count == 0:
            raise ValueError("trajectories must not be empty")
        return tuple(
            cls(states=torch.stack(by_length[length][0]), actions=torch.stack(by_length[length][1]))
            for length in sorted(by_length, reverse=True)
        )

    @property
    def num_trajectories(self) -> int:
        """``N``."""
        return self.states.shape[0]

    @property
    def horizon(self) -> int:
        """``T``."""
        return self.states.shape[1]

    def check(self, mdp: TabularMDP) -> None:
        """Raise a ``ValueError`` if a state or action does not exist in ``mdp``."""
        if int(self.states.max()) >= mdp.num_states:
            raise ValueError(f"demonstrated states must be < {mdp.num_states}; got {int(self.states.max())}")
        if int(self.actions.max()) >= mdp.num_actions:
            raise ValueError(f"demonstrated actions must be < {mdp.num_actions}; got {int(self.actions.max())}")

    def state_action_counts(self, mdp: TabularMDP) -> Tensor:
        """``S x A`` counts ``mu_sa(s, a)`` of demonstrated pairs, in the MDP's dtype and device."""
        self.check(mdp)
        flat = (self.states * mdp.num_actions + self.actions).reshape(-1).to(mdp.device)
        counts = torch.zeros(mdp.num_states * mdp.num_actions, dtype=mdp.dtype, device=mdp.device)
        counts.index_add_(0, flat, torch.ones_like(flat, dtype=mdp.dtype))
        return counts.view(mdp.num_states, mdp.num_actions)

    def start_weights(self, mdp: TabularMDP) -> Tensor:
        """``S`` weights ``mu_s - gamma sum_{i,t} P(. | s_it, a_it)``.

        With these as the start of the discounted flow, ``D = (I - gamma P_pi^T)^-1 d_0``, the
        gradient of the demonstrations' log-likelihood in a state reward is exactly
        ``mu_s - D`` (the toolkit's ``gpirlgetstatistics`` / ``maxentrun`` "initD").
        """
        counts = self.state_action_counts(mdp)
        return counts.sum(-1) - mdp.discount * mdp.pushforward(counts)


def _trajectory_arrays(index: int, trajectory: TrajectoryLike) -> tuple[Tensor, Tensor]:
    """The ``T`` states (from the ``T + 1`` observations) and ``T`` actions of one trajectory."""
    where = f"trajectory {index}"
    if not hasattr(trajectory, "obs") or not hasattr(trajectory, "acts"):
        raise ValueError(f"{where} must have obs and acts (as imitation's Trajectory); got {type(trajectory).__name__}")
    obs = trajectory.obs
    if isinstance(obs, dict) or type(obs).__name__ == "DictObs":
        raise ValueError(f"{where}: dict observations are not states; roll out with observations that are states")
    obs = np.asarray(obs.detach().cpu() if isinstance(obs, Tensor) else obs)
    if obs.ndim == 2:
        one_hot = obs.shape[1] > 0 and ((obs == 0) | (obs == 1)).all() and (obs.sum(1) == 1).all()
        if not one_hot:
            raise ValueError(
                f"{where}: observations of shape {obs.shape} are not one-hot states; a POMDP's observation "
                "vectors do not name states: roll out through seals' ExposePOMDPStateWrapper"
            )
        obs = obs.argmax(1)
    try:
        states = as_index_tensor(f"{where}'s obs", obs, ndim=1)
        actions = as_index_tensor(f"{where}'s acts", trajectory.acts, ndim=1)
    except ValueError as err:
        raise ValueError(f"{err} (states as integers or one-hot rows, actions as integers)") from None
    if states.shape[0] != actions.shape[0] + 1 or actions.shape[0] == 0:
        raise ValueError(
            f"{where} must have T + 1 observations for T >= 1 actions; got {states.shape[0]} and {actions.shape[0]}"
        )
    return states[:-1].cpu(), actions.cpu()


def sample_demonstrations(
    mdp: TabularMDP,
    policy: Tensor,
    *,
    num_trajectories: int,
    horizon: int,
    generator: torch.Generator | None = None,
    initial: Tensor | None = None,
) -> Demonstration:
    """Roll out a stationary policy from random starts (the toolkit's ``sampleexamples``).

    Args:
        mdp: The MDP.
        policy: ``S x A`` action probabilities.
        num_trajectories: ``N``, a positive integer (Python or numpy).
        horizon: ``T``, steps per trajectory, a positive integer (Python or numpy).
        generator: The source of randomness (sampling runs on the CPU).
        initial: ``S`` start distribution; uniform over states by default, as the toolkit.

    Returns:
        A :class:`Demonstration` with ``N x T`` states and actions.
    """
    num_trajectories = as_int("num_trajectories", num_trajectories, minimum=1)
    horizon = as_int("horizon", horizon, minimum=1)
    policy = check_policy(mdp, policy)
    if policy.dim() != 2:
        raise ValueError(f"policy must be one S x A table; got shape {tuple(policy.shape)}")
    policy = policy.detach().cpu().double()
    successors = mdp.successors.cpu()
    probabilities = mdp.probabilities.detach().cpu().double()
    if initial is None:
        start = torch.randint(0, mdp.num_states, (num_trajectories,), generator=generator)
    else:
        initial = check_distribution("initial", initial, num_states=mdp.num_states, like=mdp.probabilities)
        start = torch.multinomial(initial.detach().cpu().double(), num_trajectories, True, generator=generator)
    states = torch.empty(num_trajectories, horizon, dtype=torch.long)
    actions = torch.empty(num_trajectories, horizon, dtype=torch.long)
    s = start
    for t in range(horizon):
        a = torch.multinomial(policy[s], 1, generator=generator).squeeze(-1)
        states[:, t], actions[:, t] = s, a
        k = torch.multinomial(probabilities[s, a], 1, generator=generator)
        s = successors[s, a].gather(1, k).squeeze(-1)
    return Demonstration(states=states, actions=actions)

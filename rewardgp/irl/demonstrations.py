"""Demonstrations on a tabular MDP: state-action trajectories, their statistics, sampling."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._checks import as_index_tensor, as_int
from rewardgp.irl.mdp import TabularMDP, check_distribution
from rewardgp.irl.soft_vi import check_policy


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

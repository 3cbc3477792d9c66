"""The data of continuous IOC and what a task must provide (Levine and Koltun 2012, section 3).

A demonstration is a start state ``x_0`` and an action sequence ``u = (u_1, ..., u_T)``; the
deterministic dynamics ``x_t = f(x_{t-1}, u_t)`` of a task give the states, and the reward is a
sum of per-step terms ``r(x_t, u_t) = psi(phi(x_t)) + chi(u_t)`` on the task's reward inputs
``z_t = phi(x_t)``.

Three protocols, one per role, each structural (tasks do not import this module, DESIGN.md):
:class:`ControlTask` is what the Laplace likelihood and its fit need; :class:`FeaturedTask` adds
the features and samples a learner is built on (``LinearReward.for_task``, ``GPReward.for_task``);
:class:`TrueRewardTask` adds the true reward and the samples that make examples and score learned
rewards (:mod:`rewardgp.irl.trajopt`). The tasks of :mod:`rewardgp.tasks` (plane, arm, driving)
satisfy all three.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from torch import Generator, Tensor

from rewardgp._checks import as_tensor, check_finite, check_like


@dataclass(frozen=True)
class Trajectories:
    """A batch of open-loop trajectories (demonstrations, or paths to evaluate).

    Attributes:
        starts: ``N x d_x`` start states ``x_0``.
        controls: ``N x T x d_u`` action sequences ``u_1, ..., u_T``.
    """

    starts: Tensor
    controls: Tensor

    def __post_init__(self) -> None:
        starts = as_tensor("starts", self.starts, ndim=2)
        controls = as_tensor("controls", self.controls, ndim=3)
        if starts.shape[0] != controls.shape[0]:
            raise ValueError(
                f"starts and controls must hold the same number of trajectories; "
                f"got {starts.shape[0]} and {controls.shape[0]}"
            )
        check_like("controls", controls, starts, "starts")
        check_finite("starts", starts)
        check_finite("controls", controls)
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "controls", controls)

    def __len__(self) -> int:
        return self.starts.shape[0]

    @property
    def horizon(self) -> int:
        return self.controls.shape[1]

    def subset(self, index: slice | Tensor | list[int]) -> Trajectories:
        """The trajectories at ``index`` (first dimension)."""
        return Trajectories(self.starts[index], self.controls[index])


@runtime_checkable
class ControlTask(Protocol):
    """What the Laplace likelihood and its fit need from a task: dynamics and reward inputs.

    Attributes:
        state_dim: ``d_x``.
        control_dim: ``d_u``.
        input_dim: ``d_z``, the dimension of the reward inputs.
    """

    state_dim: int
    control_dim: int
    input_dim: int

    def rollout(self, starts: Tensor, controls: Tensor) -> Tensor:
        """States ``x_1..x_T``, ``N x T x d_x``, from ``N x d_x`` starts and ``N x T x d_u`` controls."""
        ...

    def linearize(self, starts: Tensor, controls: Tensor) -> tuple[Tensor, Tensor]:
        """``A_t = df/dx`` (``N x T x d_x x d_x``) and ``B_t = df/du`` (``N x T x d_x x d_u``) at
        ``(x_{t-1}, u_t)`` along the rolled-out trajectories."""
        ...

    def reward_inputs(self, states: Tensor, *, second_order: bool = False) -> Tensor:
        """The reward inputs ``z = phi(x)``, ``... x d_z``, differentiable by autograd (twice
        when ``second_order``)."""
        ...


@runtime_checkable
class FeaturedTask(ControlTask, Protocol):
    """A :class:`ControlTask` that also gives what a learned reward is built on."""

    def state_features(self, z: Tensor) -> Tensor:
        """The linear learner's features of the reward inputs: ``... x d_z`` -> ``... x F``."""
        ...

    def control_features(self, u: Tensor) -> Tensor:
        """Control features ``c(u)``: ``... x d_u`` -> ``... x F_c``; the first one's weight fixes
        the reward's scale (e.g. ``-||u||^2``)."""
        ...

    def sample_reward_inputs(self, n: int, *, generator: Generator | None = None) -> Tensor:
        """``n x d_z`` reward inputs spread over where the task's states can go (for inducing inputs)."""
        ...


@runtime_checkable
class TrueRewardTask(ControlTask, Protocol):
    """A :class:`ControlTask` with a known true reward, for making examples and scoring learned rewards.

    Trajectory optimisation also reads two optional attributes: ``control_bound`` (each control
    coordinate kept in ``[-bound, bound]``) and ``newton_steps`` (damped Newton steps after L-BFGS).
    """

    def true_state_reward(self, z: Tensor) -> Tensor:
        """The true ``psi(z)``: ``... x d_z`` -> ``...``."""
        ...

    def true_control_reward(self, u: Tensor) -> Tensor:
        """The true ``chi(u)``: ``... x d_u`` -> ``...``."""
        ...

    def sample_starts(self, n: int, *, generator: Generator | None = None) -> Tensor:
        """``n x d_x`` random start states."""
        ...

    def sample_controls(self, n: int, *, generator: Generator | None = None) -> Tensor:
        """``n x T x d_u`` random initial controls for trajectory optimisation (strictly inside
        ``control_bound`` when the task has one)."""
        ...


@dataclass(frozen=True)
class StageReward:
    """A per-step reward ``r(x_t, u_t) = state(phi(x_t)) + control(u_t)`` with fixed parameters.

    Attributes:
        state: Maps reward inputs ``... x d_z`` to rewards ``...``.
        control: Maps controls ``... x d_u`` to rewards ``...``.
    """

    state: Callable[[Tensor], Tensor]
    control: Callable[[Tensor], Tensor]

    def per_step(self, task: ControlTask, trajectories: Trajectories) -> Tensor:
        """Rewards ``N x T`` along ``trajectories``."""
        states = task.rollout(trajectories.starts, trajectories.controls)
        return self.state(task.reward_inputs(states)) + self.control(trajectories.controls)

    def returns(self, task: ControlTask, trajectories: Trajectories) -> Tensor:
        """The summed reward of each trajectory, ``N``."""
        return self.per_step(task, trajectories).sum(-1)

"""The n-link planar arm of continuous IOC (Levine and Koltun 2012, section 7, "robot arm").

The arm of :class:`rewardgp.tasks.arm.PlanarArm` (links of total length 5, its base at the
centre of the plane's square of side 10) moves for 32 steps under simple second-order
dynamics: ``v_t = v_{t-1} + u_t / m`` (mass 100) and ``q_t = q_{t-1} + v_t``, as the reference
code's ``Robotarm/robotarmcontrol.m``. The state is the joint angles and velocities, the
control the joint torques. The reward has the plane's shape (+10 peak at the centre of the
square, four -15 pits, width 1) evaluated at the end effector, which pytorch-kinematics
computes, minus 10 times the squared torque. The same arm loads into MuJoCo for rendering.

The linear learner gets the plane's 5 x 5 grid of bumps at the end effector; the GP learner
gets the end effector's position.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from rewardgp.tasks.arm import PlanarArm
from rewardgp.tasks.plane import Plane, gaussian_bumps


@dataclass(frozen=True)
class ArmIOC:
    """The arm task.

    Attributes:
        links: Number of links (2 to 8 in the paper).
        reach: Total length of the links, split equally.
        horizon: ``T``, steps per trajectory.
        mass: ``m`` in ``v += u / m``.
        step_cost: The weight of ``-||u||^2`` in the true reward.
        size: The side of the square the reward lives on; the base sits at its centre.
        dtype: The dtype of what the task creates.
    """

    links: int = 2
    reach: float = 5.0
    horizon: int = 32
    mass: float = 100.0
    step_cost: float = 10.0
    size: float = 10.0
    dtype: torch.dtype = torch.float64
    arm: PlanarArm = field(init=False, repr=False, compare=False)
    plane: Plane = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.links, int) or self.links < 1:
            raise ValueError(f"links must be an integer >= 1; got {self.links!r}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1; got {self.horizon}")
        if not self.mass > 0:
            raise ValueError(f"mass must be positive; got {self.mass}")
        object.__setattr__(self, "arm", PlanarArm(self.links, link_lengths=self.reach / self.links, dtype=self.dtype))
        # The plane carries the reward's shape (centres, weights, width, feature grid).
        object.__setattr__(self, "plane", Plane(size=self.size, horizon=self.horizon, dtype=self.dtype))

    @property
    def state_dim(self) -> int:
        return 2 * self.links

    @property
    def control_dim(self) -> int:
        return self.links

    @property
    def input_dim(self) -> int:
        return 2

    @property
    def base(self) -> Tensor:
        """The base's position on the square, ``2``."""
        return torch.full((2,), 0.5 * self.size, dtype=self.dtype)

    # -- dynamics -------------------------------------------------------------------------------

    def rollout(self, starts: Tensor, controls: Tensor) -> Tensor:
        """``N x 2n`` starts ``(q, v)``, ``N x T x n`` torques -> ``N x T x 2n`` states."""
        n = self.links
        v = starts[..., None, n:] + torch.cumsum(controls / self.mass, dim=-2)
        q = starts[..., None, :n] + torch.cumsum(v, dim=-2)
        return torch.cat([q, v], dim=-1)

    def linearize(self, starts: Tensor, controls: Tensor) -> tuple[Tensor, Tensor]:
        """``A = [[I, I], [0, I]]`` and ``B = [I; I] / m`` at every step (the dynamics are linear)."""
        n = self.links
        eye = torch.eye(n, dtype=controls.dtype, device=controls.device)
        zero = torch.zeros_like(eye)
        A = torch.cat([torch.cat([eye, eye], -1), torch.cat([zero, eye], -1)], -2)
        B = torch.cat([eye, eye], -2) / self.mass
        shape = controls.shape[:-1]
        return A.expand(*shape, 2 * n, 2 * n), B.expand(*shape, 2 * n, n)

    def reward_inputs(self, states: Tensor, *, second_order: bool = False) -> Tensor:
        """The end effector on the square, by pytorch-kinematics: ``... x 2n`` -> ``... x 2``.

        Args:
            states: Joint angles and velocities.
            second_order: Differentiable twice (plain autograd through pytorch-kinematics);
                first-order analytical gradients otherwise, which are faster.
        """
        q = states[..., : self.links]
        return self.arm.end_effector(q, higher_order=second_order) + self.base.to(states)

    # -- the true reward and the learners' features (the plane's, at the end effector) ----------

    def centres(self) -> Tensor:
        """``5 x 2``: the peak, then the four pits."""
        return self.plane.centres()

    def true_state_reward(self, z: Tensor) -> Tensor:
        """The plane's bumps at the end effector, ``... x 2`` -> ``...``."""
        return self.plane.true_state_reward(z)

    def true_control_reward(self, u: Tensor) -> Tensor:
        """``-10 ||u||^2``."""
        return -self.step_cost * (u * u).sum(-1)

    def state_features(self, z: Tensor) -> Tensor:
        """The plane's 5 x 5 grid of bumps at the end effector."""
        return gaussian_bumps(z, self.plane.grid_centres(), self.plane.width)

    def control_features(self, u: Tensor) -> Tensor:
        """``-||u||^2``."""
        return -(u * u).sum(-1, keepdim=True)

    # -- sampling -------------------------------------------------------------------------------

    def sample_starts(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x 2 links``: angles uniform on ``[-pi, pi)``, zero velocities (the reference's
        ``robotarmsamplestates``)."""
        q = (torch.rand(n, self.links, generator=generator, dtype=self.dtype) * 2.0 - 1.0) * torch.pi
        return torch.cat([q, torch.zeros_like(q)], dim=-1)

    def sample_controls(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x T x links`` random torques, standard deviation 5 (``robotarmsamplecontrols``)."""
        return torch.randn(n, self.horizon, self.links, generator=generator, dtype=self.dtype) * 5.0

    def sample_reward_inputs(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x 2`` end-effector positions of random postures."""
        with torch.no_grad():
            return self.reward_inputs(self.sample_starts(n, generator=generator))

    # -- rendering ------------------------------------------------------------------------------

    def joint_path(self, start: Tensor, controls: Tensor) -> Tensor:
        """``(T + 1) x links`` joint angles of one trajectory, the start included."""
        states = self.rollout(start.unsqueeze(0), controls.unsqueeze(0))[0]
        return torch.cat([start[None, : self.links], states[:, : self.links]], dim=0)

    def render(self, start: Tensor, controls: Tensor, **kwargs: object) -> np.ndarray:
        """MuJoCo frames of one trajectory seen from above, the peak and pits as markers.

        Args:
            start: ``2 links`` start state.
            controls: ``T x links`` torques.
            **kwargs: Passed to :meth:`PlanarArm.render` (``width``, ``height``, ``every``).

        Returns:
            ``frames x height x width x 3`` uint8.
        """
        markers = self.centres() - self.base  # in the arm's frame, whose origin is the base
        return self.arm.render(self.joint_path(start, controls), markers=markers, **kwargs)  # type: ignore[arg-type]

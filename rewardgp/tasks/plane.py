"""The 2D plane of continuous IOC (Levine and Koltun 2012, section 7, "2D point navigation").

A point moves on a square of side 10 by ``x_t = x_{t-1} + u_t`` for 16 steps. The true reward is
a +10 Gaussian peak at the centre and four -15 pits at 0.3 and 0.7 of the side in each
coordinate, each ``exp(-1/2 w ||x - c||^2)`` with ``w = 1`` (the reference code's ``width`` is a
precision, ``Objectworld/objectworldfeatures.m``, fixed "flower petal" pattern), minus 40 times
the squared control. Controls are bounded by 0.6 in each coordinate.

The linear learner gets a 5 x 5 grid of the same Gaussian bumps (centres at 0.1, 0.3, ..., 0.9 of
the side); the GP learner gets the position itself. The task knows nothing of learners
(DESIGN.md): it gives dynamics, reward inputs, features, the true reward, and a discretised MDP
for the tabular baseline.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import Tensor


def gaussian_bumps(points: Tensor, centres: Tensor, width: float) -> Tensor:
    """``exp(-1/2 width ||p - c||^2)`` for ``... x 2`` points and ``K x 2`` centres: ``... x K``.

    The squared distance is a sum of squared differences (not the quadratic expansion), so its
    second derivative stays exact where a point sits on a centre.
    """
    diff = points.unsqueeze(-2) - centres.to(points)
    return torch.exp(-0.5 * width * (diff * diff).sum(-1))


@dataclass(frozen=True)
class Plane:
    """The plane task.

    Attributes:
        size: The side of the square.
        horizon: ``T``, steps per trajectory.
        control_bound: Each control coordinate lies in ``[-bound, bound]``.
        step_cost: The weight of ``-||u||^2`` in the true reward.
        peak: The weight of the centre bump.
        pit: The weight of each of the four pits.
        width: The precision ``w`` of every bump.
        grid: Bumps per side of the linear learner's feature grid.
        dtype: The dtype of what the task creates (samples, centres).
    """

    size: float = 10.0
    horizon: int = 16
    control_bound: float = 0.6
    step_cost: float = 40.0
    peak: float = 10.0
    pit: float = -15.0
    width: float = 1.0
    grid: int = 5
    dtype: torch.dtype = torch.float64

    state_dim: int = 2
    control_dim: int = 2
    input_dim: int = 2

    def __post_init__(self) -> None:
        if self.size <= 0:
            raise ValueError(f"size must be positive; got {self.size}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1; got {self.horizon}")
        if self.control_bound <= 0:
            raise ValueError(f"control_bound must be positive; got {self.control_bound}")
        if self.grid < 1:
            raise ValueError(f"grid must be >= 1; got {self.grid}")

    # -- dynamics -------------------------------------------------------------------------------

    def rollout(self, starts: Tensor, controls: Tensor) -> Tensor:
        """``x_t = x_0 + sum_{s<=t} u_s``: ``N x 2`` starts, ``N x T x 2`` controls -> ``N x T x 2``."""
        return starts.unsqueeze(-2) + torch.cumsum(controls, dim=-2)

    def linearize(self, starts: Tensor, controls: Tensor) -> tuple[Tensor, Tensor]:
        """``A_t = B_t = I``: ``N x T x 2 x 2`` each."""
        eye = torch.eye(2, dtype=controls.dtype, device=controls.device)
        shape = (*controls.shape[:-1], 2, 2)
        return eye.expand(shape), eye.expand(shape)

    def reward_inputs(self, states: Tensor, *, second_order: bool = False) -> Tensor:
        """The position itself (affine: every order of derivative is exact)."""
        return states

    # -- the true reward ------------------------------------------------------------------------

    def centres(self) -> Tensor:
        """``5 x 2``: the peak first, then the four pits."""
        a, b = 0.3 * self.size, 0.7 * self.size
        c = 0.5 * self.size
        return torch.tensor([[c, c], [a, a], [b, a], [a, b], [b, b]], dtype=self.dtype)

    def true_weights(self) -> Tensor:
        """The weights of :meth:`centres`' bumps in the true reward, ``5``."""
        return torch.tensor([self.peak] + [self.pit] * 4, dtype=self.dtype)

    def true_state_reward(self, z: Tensor) -> Tensor:
        """``10 b(z; centre) - 15 sum_pits b(z; pit)``: ``... x 2`` -> ``...``."""
        return gaussian_bumps(z, self.centres(), self.width) @ self.true_weights().to(z)

    def true_control_reward(self, u: Tensor) -> Tensor:
        """``-40 ||u||^2``: ``... x 2`` -> ``...``."""
        return -self.step_cost * (u * u).sum(-1)

    # -- the learners' features -----------------------------------------------------------------

    def grid_centres(self) -> Tensor:
        """``grid^2 x 2`` centres at ``(0.1 + 0.2 i) size`` (for ``grid = 5``), x fastest."""
        step = 1.0 / self.grid
        ticks = [(0.5 + i) * step * self.size for i in range(self.grid)]
        return torch.tensor([[x, y] for y, x in itertools.product(ticks, ticks)], dtype=self.dtype)

    def state_features(self, z: Tensor) -> Tensor:
        """The linear learner's grid of bumps: ``... x 2`` -> ``... x grid^2``."""
        return gaussian_bumps(z, self.grid_centres(), self.width)

    def control_features(self, u: Tensor) -> Tensor:
        """``-||u||^2`` as the single control feature: ``... x 2`` -> ``... x 1``."""
        return -(u * u).sum(-1, keepdim=True)

    # -- sampling -------------------------------------------------------------------------------

    def sample_starts(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x 2`` start positions uniform on the square."""
        return torch.rand(n, 2, generator=generator, dtype=self.dtype) * self.size

    def sample_reward_inputs(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x 2`` reward inputs (positions) uniform on the square."""
        return self.sample_starts(n, generator=generator)

    def sample_controls(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x T x 2`` random initial controls for trajectory optimisation, uniform inside the
        bounds (at 0.9 of them, strictly inside for the box transform)."""
        u = torch.rand(n, self.horizon, 2, generator=generator, dtype=self.dtype) * 2.0 - 1.0
        return 0.9 * self.control_bound * u

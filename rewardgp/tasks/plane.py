"""The 2D plane of continuous IOC (Levine and Koltun 2012, section 7, "2D point navigation").

A point moves on a square of side 10 by ``x_t = x_{t-1} + u_t`` for 16 steps. The true reward is
a +10 Gaussian peak at the centre and four -15 pits at 0.3 and 0.7 of the side in each
coordinate, each ``exp(-1/2 w ||x - c||^2)`` with ``w = 1`` (the reference code's ``width`` is a
precision, ``Objectworld/objectworldfeatures.m``, fixed "flower petal" pattern), minus 40 times
the squared control. Controls are bounded by 0.6 in each coordinate.

The linear learner gets a 5 x 5 grid of the same Gaussian bumps (centres at 0.1, 0.3, ..., 0.9 of
the side); the GP learner gets the position itself. The task knows nothing of learners
(DESIGN.md): it gives dynamics, reward inputs, features, the true reward, and a discretised MDP
for the tabular baseline (:meth:`Plane.discretize`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp.irl.mdp import TabularMDP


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

    # -- the discretised plane for the tabular baseline ----------------------------------------

    def discretize(self, *, cells: int = 30, action_cells: int = 7) -> DiscretePlane:
        """The plane as a finite-horizon tabular MDP, as the reference code's ``discretizemdp``.

        States are the centres of ``cells x cells`` square cells, actions a ``action_cells x
        action_cells`` grid over the control box; the successor of ``(s, a)`` is ``s + a`` (kept
        on the square), shared among its four surrounding centres by bilinear weights. The
        features of ``(s, a)`` are the state features at ``s + a`` and the control features of
        ``a`` (the reward of a step is read at the state it reaches).
        """
        if cells < 2 or action_cells < 2:
            raise ValueError(f"cells and action_cells must be >= 2; got {cells} and {action_cells}")
        ticks = (torch.arange(cells, dtype=self.dtype) + 0.5) * (self.size / cells)
        states = torch.stack(torch.meshgrid(ticks, ticks, indexing="xy"), -1).reshape(-1, 2)
        a_ticks = torch.linspace(-self.control_bound, self.control_bound, action_cells, dtype=self.dtype)
        actions = torch.stack(torch.meshgrid(a_ticks, a_ticks, indexing="xy"), -1).reshape(-1, 2)
        nxt = (states[:, None, :] + actions[None, :, :]).clamp(float(ticks[0]), float(ticks[-1]))
        index, weight = _bilinear(nxt, ticks)
        mdp = TabularMDP(successors=index, probabilities=weight, discount=1.0)
        features = torch.cat([self.state_features(nxt), self.control_features(actions).expand(len(states), -1, -1)], -1)
        return DiscretePlane(
            mdp=mdp, states=states, actions=actions, ticks=ticks, action_ticks=a_ticks, features=features
        )


def _bilinear(points: Tensor, ticks: Tensor) -> tuple[Tensor, Tensor]:
    """Indices ``... x 4`` (into the ``x``-fastest grid over ``ticks x ticks``) and bilinear weights
    ``... x 4`` of ``... x 2`` points (clamped onto the grid)."""
    n = ticks.shape[0]
    step = ticks[1] - ticks[0]
    rel = ((points - ticks[0]) / step).clamp(0.0, n - 1.0)
    low = rel.floor().clamp(max=n - 2).long()
    frac = rel - low
    ix, iy = low[..., 0], low[..., 1]
    fx, fy = frac[..., 0], frac[..., 1]
    index = torch.stack([iy * n + ix, iy * n + ix + 1, (iy + 1) * n + ix, (iy + 1) * n + ix + 1], -1)
    weight = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return index, weight


@dataclass(frozen=True)
class DiscretePlane:
    """The plane discretised (:meth:`Plane.discretize`).

    Attributes:
        mdp: ``S = cells^2`` states, ``A = action_cells^2`` actions, four successors, discount 1.
        states: ``S x 2`` cell centres (``x`` fastest).
        actions: ``A x 2`` controls.
        ticks: ``cells`` centre coordinates along each axis.
        action_ticks: ``action_cells`` control values along each axis.
        features: ``S x A x (F + F_c)``: state features at the successor, then control features.
    """

    mdp: TabularMDP
    states: Tensor
    actions: Tensor
    ticks: Tensor
    action_ticks: Tensor
    features: Tensor

    def state_weights(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Bilinear state indices and weights (``... x 4`` each) of ``... x 2`` positions."""
        return _bilinear(points, self.ticks)

    def action_weights(self, controls: Tensor) -> tuple[Tensor, Tensor]:
        """Bilinear action indices and weights (``... x 4`` each) of ``... x 2`` controls."""
        return _bilinear(controls, self.action_ticks)

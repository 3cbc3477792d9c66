"""Driving on a three-lane road among other cars, in three styles (after Levine and Koltun 2012,
section 7, "highway driving").

The paper learns aggressive, evasive and tailgating driving from human demonstrations on a
simulated highway. No human data ship, so here each style is demonstrated by a driver that
optimises a hand-written style reward; the learner sees only the demonstrations.

A straight road runs along ``x`` with three lanes of width 1 (centres at ``y = 0.5, 1.5, 2.5``).
The own car has state ``(x, y, heading, speed)`` and two continuous controls: the steering rate
(rad/s) and the pedal (acceleration; throttle when positive, brake when negative, one signed
control so that the dynamics stay smooth). With step ``dt``::

    x_t = x_{t-1} + v_{t-1} cos(theta_{t-1}) dt      y_t = y_{t-1} + v_{t-1} sin(theta_{t-1}) dt
    theta_t = theta_{t-1} + steer_t dt                v_t = v_{t-1} + pedal_t dt

The other cars keep their lanes and speeds; their positions and speeds are part of the state, so
that the dynamics and the reward are functions of the state alone (the dynamics are nonlinear:
continuous IOC treats their second derivative as zero).

The reward inputs are six smooth summaries of the state: lateral position, speed, heading, a
tight and a wide proximity to the other cars (sums of Gaussians of the relative position), and
a *following* term (a Gaussian of the gap to a car just ahead in the same lane). The linear
learner's features are simple functions of them; the GP learner sees them directly. Each style
reward is linear in those features, with its own weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

STYLES = ("aggressive", "evasive", "tailgating")

FEATURE_NAMES = ("lane", "off_road", "heading^2", "speed", "speed^2", "danger", "near", "follow")

# Weights of :data:`FEATURE_NAMES` in each style's true reward. Speed terms are -c (v - v*)^2
# expanded: aggressive drives at 3.2 past traffic of about 1.8, evasive keeps clear of every car
# at 2.0, the tailgater sits two car lengths behind the car ahead.
STYLE_WEIGHTS = {
    "aggressive": (1.0, -20.0, -5.0, 2 * 2.0 * 3.2, -2.0, -6.0, 0.0, 0.0),
    "evasive": (1.0, -20.0, -5.0, 2 * 1.0 * 2.0, -1.0, -4.0, -3.0, 0.0),
    "tailgating": (1.5, -20.0, -5.0, 2 * 1.0 * 2.2, -1.0, -4.0, 2.0, 5.0),
}

# Weights of -steer^2 and -pedal^2, the same for every style.
CONTROL_COSTS = (2.0, 0.5)


@dataclass(frozen=True)
class Driving:
    """The driving task.

    Attributes:
        style: One of :data:`STYLES`: which hand-written reward the demonstrator optimises.
        cars: Other cars on the road.
        horizon: ``T``, steps per trajectory.
        dt: Seconds per step.
        lanes: Number of lanes (of width 1).
        follow_gap: The gap the following term peaks at (car lengths of 1).
        newton_steps: Damped Newton steps trajectory optimisation adds after L-BFGS (the
            steering chain makes L-BFGS slow to reach stationarity here).
        dtype: The dtype of what the task creates.
    """

    style: str = "aggressive"
    cars: int = 4
    horizon: int = 32
    dt: float = 0.25
    lanes: int = 3
    follow_gap: float = 2.0
    newton_steps: int = 50
    dtype: torch.dtype = torch.float64

    def __post_init__(self) -> None:
        if self.style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}; got {self.style!r}")
        if self.cars < 1:
            raise ValueError(f"cars must be >= 1; got {self.cars}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1; got {self.horizon}")
        if not self.dt > 0:
            raise ValueError(f"dt must be positive; got {self.dt}")

    @property
    def state_dim(self) -> int:
        """Own car 4, then the other cars' ``x``, lane ``y`` and speed."""
        return 4 + 3 * self.cars

    @property
    def control_dim(self) -> int:
        return 2

    @property
    def input_dim(self) -> int:
        return 6

    @property
    def road_width(self) -> float:
        return float(self.lanes)

    def lane_centres(self) -> Tensor:
        return torch.arange(self.lanes, dtype=self.dtype) + 0.5

    # -- dynamics -------------------------------------------------------------------------------

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """One step: ``... x d_x`` states and ``... x 2`` controls -> ``... x d_x``."""
        K, dt = self.cars, self.dt
        px, py, th, v = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        cx, cy, cv = x[..., 4 : 4 + K], x[..., 4 + K : 4 + 2 * K], x[..., 4 + 2 * K :]
        own = torch.stack(
            [px + v * torch.cos(th) * dt, py + v * torch.sin(th) * dt, th + u[..., 0] * dt, v + u[..., 1] * dt], -1
        )
        return torch.cat([own, cx + cv * dt, cy, cv], dim=-1)

    def rollout(self, starts: Tensor, controls: Tensor) -> Tensor:
        """``N x d_x`` starts, ``N x T x 2`` controls -> ``N x T x d_x`` states."""
        x, states = starts, []
        for t in range(controls.shape[-2]):
            x = self.step(x, controls[..., t, :])
            states.append(x)
        return torch.stack(states, dim=-2)

    def linearize(self, starts: Tensor, controls: Tensor) -> tuple[Tensor, Tensor]:
        """``A_t = df/dx`` and ``B_t = df/du`` at ``(x_{t-1}, u_t)`` by ``torch.func`` (plain torch)."""
        with torch.no_grad():
            states = self.rollout(starts, controls)
        previous = torch.cat([starts.unsqueeze(-2), states[..., :-1, :]], dim=-2)
        flat_x = previous.reshape(-1, self.state_dim)
        flat_u = controls.reshape(-1, self.control_dim)
        jac = torch.func.vmap(torch.func.jacrev(self.step, argnums=(0, 1)))
        A, B = jac(flat_x, flat_u)
        shape = controls.shape[:-1]
        return A.reshape(*shape, self.state_dim, self.state_dim), B.reshape(*shape, self.state_dim, 2)

    # -- reward inputs, features and the style rewards -----------------------------------------

    def _relative(self, states: Tensor) -> tuple[Tensor, Tensor]:
        K = self.cars
        dx = states[..., 4 : 4 + K] - states[..., :1]
        dy = states[..., 4 + K : 4 + 2 * K] - states[..., 1:2]
        return dx, dy

    def reward_inputs(self, states: Tensor, *, second_order: bool = False) -> Tensor:
        """``(y, speed, heading, danger, near, follow)``: ``... x d_x`` -> ``... x 6``.

        ``danger = sum_k exp(-1/2 ((dx_k / 1.2)^2 + (dy_k / 0.5)^2))`` and ``near`` the same with
        widths 3 and 1.2; ``follow = sum_k exp(-1/2 (((dx_k - gap) / 0.75)^2 + (dy_k / 0.3)^2))``,
        for the other cars' positions ``(dx_k, dy_k)`` relative to the own car.
        """
        dx, dy = self._relative(states)
        danger = torch.exp(-0.5 * ((dx / 1.2) ** 2 + (dy / 0.5) ** 2)).sum(-1)
        near = torch.exp(-0.5 * ((dx / 3.0) ** 2 + (dy / 1.2) ** 2)).sum(-1)
        follow = torch.exp(-0.5 * (((dx - self.follow_gap) / 0.75) ** 2 + (dy / 0.3) ** 2)).sum(-1)
        return torch.stack([states[..., 1], states[..., 3], states[..., 2], danger, near, follow], dim=-1)

    def state_features(self, z: Tensor) -> Tensor:
        """:data:`FEATURE_NAMES` from the reward inputs: ``... x 6`` -> ``... x 8``.

        ``lane = sum_l exp(-1/2 ((y - c_l) / 0.25)^2)``; ``off_road`` is the squared softplus
        distance beyond 0.25 from either edge (zero on the road, quadratic off it).
        """
        y, v, th = z[..., 0], z[..., 1], z[..., 2]
        lane = torch.exp(-0.5 * ((y.unsqueeze(-1) - self.lane_centres().to(z)) / 0.25) ** 2).sum(-1)
        sharp = 10.0
        below = F.softplus(sharp * (0.25 - y)) / sharp
        above = F.softplus(sharp * (y - (self.road_width - 0.25))) / sharp
        off_road = below**2 + above**2
        return torch.stack([lane, off_road, th * th, v, v * v, z[..., 3], z[..., 4], z[..., 5]], dim=-1)

    def true_weights(self) -> Tensor:
        """The style's weights of :data:`FEATURE_NAMES`."""
        return torch.tensor(STYLE_WEIGHTS[self.style], dtype=self.dtype)

    def true_state_reward(self, z: Tensor) -> Tensor:
        return self.state_features(z) @ self.true_weights().to(z)

    def true_control_reward(self, u: Tensor) -> Tensor:
        """``-2 steer^2 - 0.5 pedal^2``."""
        c = torch.tensor(CONTROL_COSTS, dtype=u.dtype, device=u.device)
        return -(u * u) @ c

    def control_features(self, u: Tensor) -> Tensor:
        """``(-steer^2, -pedal^2)``."""
        return -(u * u)

    # -- sampling -------------------------------------------------------------------------------

    def sample_starts(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x d_x`` scenes: the own car at ``x = 0`` in a random lane at speed 1.8 to 2.4; the
        other cars in random lanes 3 to 25 ahead at speeds 1.5 to 2.1."""
        K = self.cars
        g = generator
        lane = torch.randint(self.lanes, (n,), generator=g)
        own = torch.zeros(n, 4, dtype=self.dtype)
        own[:, 1] = lane.to(self.dtype) + 0.5
        own[:, 3] = 1.8 + 0.6 * torch.rand(n, generator=g, dtype=self.dtype)
        cx = 3.0 + 22.0 * torch.rand(n, K, generator=g, dtype=self.dtype)
        cy = torch.randint(self.lanes, (n, K), generator=g).to(self.dtype) + 0.5
        cv = 1.5 + 0.6 * torch.rand(n, K, generator=g, dtype=self.dtype)
        return torch.cat([own, cx, cy, cv], dim=-1)

    def sample_controls(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x T x 2`` random initial controls (standard deviation 0.3 rad/s and 0.3)."""
        return 0.3 * torch.randn(n, self.horizon, 2, generator=generator, dtype=self.dtype)

    def sample_reward_inputs(self, n: int, *, generator: torch.Generator | None = None) -> Tensor:
        """``n x 6`` reward inputs of random scenes with the own car moved anywhere near traffic."""
        starts = self.sample_starts(n, generator=generator)
        starts[:, 0] = 25.0 * torch.rand(n, generator=generator, dtype=self.dtype)
        starts[:, 1] = self.road_width * torch.rand(n, generator=generator, dtype=self.dtype)
        starts[:, 2] = 0.2 * (torch.rand(n, generator=generator, dtype=self.dtype) - 0.5)
        starts[:, 3] = 1.0 + 2.5 * torch.rand(n, generator=generator, dtype=self.dtype)
        return self.reward_inputs(starts)

    # -- how a driver drives --------------------------------------------------------------------

    def behaviour(self, starts: Tensor, controls: Tensor) -> dict[str, float]:
        """What distinguishes the styles, averaged over trajectories.

        Returns:
            ``speed``: mean speed; ``lane_changes``: lane-boundary crossings per trajectory;
            ``nearest``: mean over steps of the distance to the nearest other car;
            ``gap_ahead``: mean over steps with a car ahead in the own lane (within 10) of the
            gap to it (nan if never).
        """
        with torch.no_grad():
            states = self.rollout(starts, controls)
            dx, dy = self._relative(states)
            lane = torch.clamp(torch.floor(states[..., 1]), 0, self.lanes - 1)
            path = torch.cat([torch.clamp(torch.floor(starts[:, None, 1]), 0, self.lanes - 1), lane], dim=1)
            changes = (path[:, 1:] != path[:, :-1]).sum(-1).to(self.dtype)
            nearest = torch.sqrt(dx**2 + dy**2).min(-1).values
            ahead = (dx > 0) & (dx < 10) & (dy.abs() < 0.5)
            gap = torch.where(ahead, dx, torch.full_like(dx, math.inf)).min(-1).values
            has = torch.isfinite(gap)
        return {
            "speed": float(states[..., 3].mean()),
            "lane_changes": float(changes.mean()),
            "nearest": float(nearest.mean()),
            "gap_ahead": float(gap[has].mean()) if bool(has.any()) else math.nan,
        }

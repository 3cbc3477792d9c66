"""Discrete dynamic movement primitives, one per degree of freedom, batched and differentiable.

The transformation, canonical and forcing systems are those of Ijspeert, Nakanishi, Hoffmann,
Pastor and Schaal, "Dynamical movement primitives: learning attractor models for motor
behaviors", Neural Computation 25(2), 2013 (the discrete system of their Sec. 2)::

    tau * dz/dt = alpha_z * (beta_z * (g_f - y) - z) + f(x)
    tau * dy/dt = z
    tau * dx/dt = -alpha_x * x,                         x(0) = 1
    f(x)        = alpha_z * beta_z * sum_i psi_i(x) * w_i * (x / c_i) / sum_j psi_j(x)
    psi_i(x)    = exp(-h_i * (x - c_i)^2)

with two departures, both documented where they matter:

* The forcing term is not scaled by ``(g - y0)``: that factor vanishes when a joint's goal
  equals its start and makes the weights' meaning depend on the goal. Instead each weight is
  scaled by the spring constant ``alpha_z * beta_z`` and by ``1 / c_i``, so that ``w_i`` is,
  around the time of basis ``i``'s centre, the shift (in the joint's own unit, rad) of the
  spring's equilibrium. For ``g != y0`` this only rescales Ijspeert's weights (the same
  movements); for ``g = y0`` it keeps the forcing term that his form loses.
* Optionally the goal is low-pass filtered, ``tau * dg_f/dt = alpha_g * (g - g_f)`` with
  ``g_f(0) = y0``, a first-order goal filter as the DMP literature uses for goal changes. It
  removes the jump of the acceleration at the start (``alpha_z * beta_z * (g - y0) / tau^2``
  without it). ``alpha_g=None`` turns it off (``g_f = g``).

Integration is semi-implicit Euler at ``dt = duration / steps``, ``tau = duration``. The
system is linear in the start ``y0``, the goal ``g`` and the weights ``w`` (the forcing term
does not depend on ``y``), so :class:`DMP` integrates it once for unit inputs and a rollout
is one matrix product: exact (to rounding) and cheap for thousands of rollouts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._checks import as_tensor


@dataclass(frozen=True)
class DMPTrajectory:
    """A batch of DMP rollouts sampled at ``T`` times ``0, dt, ..., horizon`` (``T = steps + 1`` by default).

    Attributes:
        positions: ``... x T x J`` positions ``y``.
        velocities: ``... x T x J`` velocities ``dy/dt = z / tau``.
        accelerations: ``... x T x J`` accelerations ``d2y/dt2``, each the value the
            transformation system has at that sample (the one the Euler step from it uses).
    """

    positions: Tensor
    velocities: Tensor
    accelerations: Tensor


class DMP:
    """Discrete DMPs with ``basis`` Gaussian basis functions each, for any number of joints.

    Args:
        basis: Basis functions per degree of freedom (``K``).
        duration: Movement duration in seconds; also the time constant ``tau``.
        steps: Euler steps; trajectories have ``steps + 1`` samples, start included.
        alpha_z: Damping gain of the transformation system.
        beta_z: Stiffness ratio; ``alpha_z / 4`` (critical damping) by default.
        alpha_x: Decay rate of the canonical system.
        alpha_g: Rate of the goal filter, or ``None`` for none.
        last_centre: Time of the last basis centre as a fraction of the duration; the
            centres are evenly spaced in time from 0 to it, so that the forcing term has
            faded (by ``exp(-alpha_x * (1 - last_centre))`` and more) when the movement ends.
        horizon: Integrate until this time (s), ``duration`` by default; a longer horizon
            shows the movement settle at its goal once the forcing term has vanished.

    Attributes:
        centres: ``K`` basis centres ``c_i`` in phase ``x``.
        widths: ``K`` basis widths ``h_i``.
        times: ``T`` sample times (s), ``0`` to ``horizon``.
        samples: ``T``, the number of samples (``steps + 1`` when the horizon is the duration).
        dt: The step (s).
    """

    def __init__(
        self,
        *,
        basis: int = 5,
        duration: float = 1.0,
        steps: int = 100,
        alpha_z: float = 25.0,
        beta_z: float | None = None,
        alpha_x: float = 6.0,
        alpha_g: float | None = None,
        last_centre: float = 0.6,
        horizon: float | None = None,
    ):
        if not isinstance(basis, int) or basis < 1:
            raise ValueError(f"basis must be an integer >= 1; got {basis!r}")
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be an integer >= 1; got {steps!r}")
        for name, value in (("duration", duration), ("alpha_z", alpha_z), ("alpha_x", alpha_x)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite; got {value}")
        beta_z = alpha_z / 4 if beta_z is None else beta_z
        if not (math.isfinite(beta_z) and beta_z > 0):
            raise ValueError(f"beta_z must be positive and finite; got {beta_z}")
        if alpha_g is not None and not (math.isfinite(alpha_g) and alpha_g > 0):
            raise ValueError(f"alpha_g must be positive and finite, or None; got {alpha_g}")
        if not 0 <= last_centre <= 1:
            raise ValueError(f"last_centre must lie in [0, 1]; got {last_centre}")
        horizon = duration if horizon is None else horizon
        samples = round(horizon * steps / duration)
        if not (math.isfinite(horizon) and samples >= 1 and abs(samples * duration / steps - horizon) < 1e-9):
            raise ValueError(f"horizon must be a positive multiple of dt = duration / steps; got {horizon}")
        if alpha_z * duration / steps >= 1:
            raise ValueError(f"the Euler step is unstable: alpha_z * dt = {alpha_z * duration / steps} must be < 1")
        self.basis = basis
        self.duration = float(duration)
        self.steps = steps
        self.alpha_z = float(alpha_z)
        self.beta_z = float(beta_z)
        self.alpha_x = float(alpha_x)
        self.alpha_g = None if alpha_g is None else float(alpha_g)
        self.last_centre = float(last_centre)
        self.dt = self.duration / steps
        self.samples = samples + 1
        dtype = torch.float64
        self.times = torch.arange(self.samples, dtype=dtype) * self.dt
        centre_times = (
            torch.linspace(0.0, last_centre, basis, dtype=dtype) if basis > 1 else torch.zeros(1, dtype=dtype)
        )
        self.centres = torch.exp(-self.alpha_x * centre_times)
        if basis > 1:
            gaps = self.centres[:-1] - self.centres[1:]
            self.widths = 1.0 / torch.cat([gaps, gaps[-1:]]) ** 2
        else:
            self.widths = torch.ones(1, dtype=dtype)
        self._responses = self._integrate_unit_inputs()
        self._cache: dict[tuple[torch.dtype, torch.device], tuple[Tensor, Tensor, Tensor]] = {}

    def __repr__(self) -> str:
        return (
            f"DMP(basis={self.basis}, duration={self.duration}, steps={self.steps}, alpha_z={self.alpha_z}, "
            f"beta_z={self.beta_z}, alpha_x={self.alpha_x}, alpha_g={self.alpha_g})"
        )

    @property
    def phase(self) -> Tensor:
        """``T`` canonical-system phase ``x`` at the sample times (exact, ``exp(-alpha_x t / tau)``)."""
        return torch.exp(-self.alpha_x * self.times / self.duration)

    def forcing_basis(self) -> Tensor:
        """``T x K`` matrix ``B`` with ``f(x(t)) = alpha_z * beta_z * B[t] @ w`` (float64)."""
        x = self.phase[:, None]
        psi = torch.exp(-self.widths * (x - self.centres) ** 2)
        return psi * (x / self.centres) / psi.sum(-1, keepdim=True)

    def _integrate_unit_inputs(self) -> Tensor:
        """Integrate for the unit inputs ``y0``, ``g``, ``w_1 .. w_K``: ``3 x T x (2 + K)``."""
        K, dt, tau = self.basis, self.dt, self.duration
        eye = torch.eye(2 + K, dtype=torch.float64)
        y0, g, w = eye[0], eye[1], eye[2:]  # each column of the batch is one unit input
        forcing = self.alpha_z * self.beta_z * self.forcing_basis() @ w  # T x (2 + K)
        y, z = y0.clone(), torch.zeros_like(y0)
        g_f = y0.clone() if self.alpha_g is not None else g.clone()
        positions, velocities, accelerations = [], [], []
        for k in range(self.samples):
            zdot = (self.alpha_z * (self.beta_z * (g_f - y) - z) + forcing[k]) / tau
            positions.append(y)
            velocities.append(z / tau)
            accelerations.append(zdot / tau)
            z = z + dt * zdot
            y = y + dt * z / tau
            if self.alpha_g is not None:
                g_f = g_f + dt * self.alpha_g * (g - g_f) / tau
        return torch.stack([torch.stack(positions), torch.stack(velocities), torch.stack(accelerations)])

    def _maps(self, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        key = (dtype, device)
        if key not in self._cache:
            r = self._responses.to(dtype=dtype, device=device)
            self._cache[key] = (r[0], r[1], r[2])
        return self._cache[key]

    def rollout(self, start: Tensor, goal: Tensor, weights: Tensor) -> DMPTrajectory:
        """Roll out one DMP per degree of freedom, for a batch.

        Args:
            start: ``... x J`` start positions ``y0`` (the movement starts at rest).
            goal: ``... x J`` goals ``g``.
            weights: ``... x J x K`` basis weights ``w`` (see the module docstring for their unit).

        Returns:
            A :class:`DMPTrajectory` of ``... x T x J`` tensors, differentiable in all inputs;
            dtype and device follow ``weights``.
        """
        weights = as_tensor("weights", weights)
        if weights.dim() < 2 or weights.shape[-1] != self.basis:
            raise ValueError(f"weights must have shape ... x J x {self.basis}; got {tuple(weights.shape)}")
        start = as_tensor("start", start).to(weights)
        goal = as_tensor("goal", goal).to(weights)
        try:
            batch = torch.broadcast_shapes(start.shape, goal.shape, weights.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"start {tuple(start.shape)}, goal {tuple(goal.shape)} and weights {tuple(weights.shape)} "
                "must broadcast to ... x J (weights ... x J x K)"
            ) from err
        inputs = torch.cat(
            [start.expand(batch)[..., None], goal.expand(batch)[..., None], weights.expand(*batch, self.basis)], -1
        )  # ... x J x (2 + K)
        pos, vel, acc = self._maps(weights.dtype, weights.device)
        return DMPTrajectory(
            positions=torch.einsum("...jm,tm->...tj", inputs, pos),
            velocities=torch.einsum("...jm,tm->...tj", inputs, vel),
            accelerations=torch.einsum("...jm,tm->...tj", inputs, acc),
        )

"""Constraints by transforms: each maps an unconstrained tensor onto the constrained set.

The optimiser works on the unconstrained value ``z`` and hands the objective
``x = constraint.forward(z)``, so L-BFGS never leaves the feasible set.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


class Constraint(ABC):
    """A smooth bijection from the real line onto a constrained interval."""

    @abstractmethod
    def forward(self, z: Tensor) -> Tensor:
        """Map an unconstrained ``z`` to the constrained ``x`` (any shape, elementwise)."""

    @abstractmethod
    def inverse(self, x: Tensor) -> Tensor:
        """Map a constrained ``x`` back to ``z``; raises if ``x`` lies outside the set."""

    @abstractmethod
    def check(self, name: str, x: Tensor) -> None:
        """Raise a ``ValueError`` naming ``name`` if ``x`` lies outside the open set."""


@dataclass(frozen=True)
class Unconstrained(Constraint):
    """The identity: no constraint."""

    def forward(self, z: Tensor) -> Tensor:
        return z

    def inverse(self, x: Tensor) -> Tensor:
        return x

    def check(self, name: str, x: Tensor) -> None:
        return None


@dataclass(frozen=True)
class Positive(Constraint):
    """``x > lower`` through ``x = lower + softplus(z)``.

    Softplus rather than ``exp``: it is close to linear away from the bound, so an
    objective with its optimum far from the bound keeps the curvature L-BFGS sees.
    """

    lower: float = 0.0

    def forward(self, z: Tensor) -> Tensor:
        return self.lower + F.softplus(z)

    def inverse(self, x: Tensor) -> Tensor:
        y = x - self.lower
        # log(expm1(y)), stable for small and large y.
        return y + torch.log(-torch.expm1(-y))

    def check(self, name: str, x: Tensor) -> None:
        if not bool((x > self.lower).all()):
            raise ValueError(f"{name} must start above its lower bound {self.lower}; got minimum {x.min().item()}")


@dataclass(frozen=True)
class Interval(Constraint):
    """``lower < x < upper`` through a scaled logistic sigmoid."""

    lower: float
    upper: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower < self.upper):
            raise ValueError(f"Interval needs finite lower < upper; got ({self.lower}, {self.upper})")

    def forward(self, z: Tensor) -> Tensor:
        return self.lower + (self.upper - self.lower) * torch.sigmoid(z)

    def inverse(self, x: Tensor) -> Tensor:
        u = (x - self.lower) / (self.upper - self.lower)
        return torch.log(u) - torch.log1p(-u)

    def check(self, name: str, x: Tensor) -> None:
        if not bool(((x > self.lower) & (x < self.upper)).all()):
            raise ValueError(
                f"{name} must start inside ({self.lower}, {self.upper}); "
                f"got values in [{x.min().item()}, {x.max().item()}]"
            )

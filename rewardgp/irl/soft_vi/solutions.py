"""What the solvers return: frozen dataclasses with their shapes."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor


@dataclass(frozen=True)
class SoftSolution:
    """The soft-optimal solution for a reward (discounted, infinite horizon).

    Attributes:
        values: ``... x S`` soft values ``V``.
        q_values: ``... x S x A`` soft action values ``Q``.
        log_policy: ``... x S x A`` ``log pi(a | s) = Q(s, a) - V(s)``, normalised.
        iterations: Sweeps the forward iteration took.
        converged: Whether the guaranteed error fell below the tolerance.
    """

    values: Tensor
    q_values: Tensor
    log_policy: Tensor
    iterations: int
    converged: bool

    @property
    def policy(self) -> Tensor:
        """``... x S x A`` action probabilities ``pi(a | s)``."""
        return self.log_policy.exp()


@dataclass(frozen=True)
class FiniteSoftSolution:
    """The soft-optimal solution over a finite horizon ``T`` (time-varying policy).

    Attributes:
        values: ``... x T x S`` soft values ``V_t``, ``t = 0..T-1`` (``V_T = 0``).
        log_policy: ``... x T x S x A`` ``log pi_t(a | s) = Q_t(s, a) - V_t(s)``, a strided view
            of action-major memory (``... x T x A x S``), the layout the visitation pass reads.
    """

    values: Tensor
    log_policy: Tensor

    @property
    def q_values(self) -> Tensor:
        """``... x T x S x A`` soft action values ``Q_t = log pi_t + V_t``, computed on request."""
        return self.log_policy + self.values.unsqueeze(-1)

    @property
    def policy(self) -> Tensor:
        """``... x T x S x A`` action probabilities ``pi_t(a | s)``."""
        return self.log_policy.exp()


@dataclass(frozen=True)
class HardSolution:
    """The optimal (greedy) solution for a reward from hard value iteration.

    Attributes:
        values: ``... x S`` optimal values ``V*``.
        q_values: ``... x S x A``.
        actions: ``... x S`` greedy actions (lowest index among ties).
        policy: ``... x S x A`` the greedy policy as one-hot rows.
        iterations: Sweeps taken.
        converged: Whether the guaranteed error fell below the tolerance.
    """

    values: Tensor
    q_values: Tensor
    actions: Tensor
    policy: Tensor
    iterations: int
    converged: bool

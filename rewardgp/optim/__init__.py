"""The shared autograd optimiser: L-BFGS over named, constrained parameters."""

from rewardgp.optim.minimize import OptimizeResult, minimize
from rewardgp.optim.transforms import Constraint, Interval, Positive, Unconstrained

__all__ = ["Constraint", "Interval", "OptimizeResult", "Positive", "Unconstrained", "minimize"]

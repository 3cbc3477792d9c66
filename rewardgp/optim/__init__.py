"""The shared optimisers: L-BFGS over named, constrained parameters (autograd), and damped
Newton for batches of small convex problems with closed-form derivatives."""

from rewardgp.optim.minimize import OptimizeResult, minimize
from rewardgp.optim.newton import newton
from rewardgp.optim.transforms import Constraint, Interval, Positive, Unconstrained

__all__ = ["Constraint", "Interval", "OptimizeResult", "Positive", "Unconstrained", "minimize", "newton"]

"""The upper-level policy over movement-primitive parameters and episodic contextual REPS."""

from rewardgp.policy.gaussian import LinearGaussianPolicy, floor_eigenvalues
from rewardgp.policy.reps import (
    EpisodicREPS,
    REPSUpdate,
    REPSWeights,
    dual,
    mixture_log_importance,
    reps_weights,
    reps_weights_batch,
)

__all__ = [
    "EpisodicREPS",
    "LinearGaussianPolicy",
    "REPSUpdate",
    "REPSWeights",
    "dual",
    "floor_eigenvalues",
    "mixture_log_importance",
    "reps_weights",
    "reps_weights_batch",
]

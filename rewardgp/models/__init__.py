"""Reward models: outcomes in, posterior out (BoTorch's ``Model``)."""

from rewardgp.models.deep_kernel import DeepKernelRewardGP, mlp_feature_extractor
from rewardgp.models.gp import Hyperparameters, RewardGP, check_outcomes_and_ratings
from rewardgp.models.kernels import squared_exponential

__all__ = [
    "DeepKernelRewardGP",
    "Hyperparameters",
    "RewardGP",
    "check_outcomes_and_ratings",
    "mlp_feature_extractor",
    "squared_exponential",
]

"""Reward models: outcomes in, posterior out (BoTorch's ``Model``).

Models by name: :data:`MODELS` holds the factories (``"gp"``, ``"matern"``, ``"deep_kernel"``
and your own), :func:`build_model` builds one and records its :class:`ModelSpec`.
"""

from rewardgp.models.deep_kernel import DeepKernelRewardGP, mlp_feature_extractor
from rewardgp.models.feedback_gp import FeedbackGP
from rewardgp.models.gp import Hyperparameters, RewardGP, check_outcomes_and_ratings
from rewardgp.models.kernels import squared_exponential
from rewardgp.models.registry import MODELS, ModelFactory, ModelSpec, build_model
from rewardgp.models.sequence import PretrainedSequenceRewardGP, SequenceDeepKernelRewardGP

__all__ = [
    "MODELS",
    "DeepKernelRewardGP",
    "FeedbackGP",
    "Hyperparameters",
    "ModelFactory",
    "ModelSpec",
    "PretrainedSequenceRewardGP",
    "RewardGP",
    "SequenceDeepKernelRewardGP",
    "build_model",
    "check_outcomes_and_ratings",
    "mlp_feature_extractor",
    "squared_exponential",
]

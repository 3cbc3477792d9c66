"""rewardgp: learning reward functions from people, in PyTorch.

Active reward learning from ratings (Daniel et al. 2014, 2015) and inverse reinforcement
learning from demonstrations (Ziebart et al. 2008; Levine et al. 2011; Levine and Koltun
2012), on one set of parts: GPyTorch reward models, BoTorch acquisition functions and one
autograd optimiser.

The main entry points are importable from here (``from rewardgp import RewardGP``); each is
imported on first use, so ``import rewardgp`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: Name -> the module it lives in.
_EXPORTS = {
    "ActiveConfig": "rewardgp.active",
    "ActiveRewardLearner": "rewardgp.active",
    "ActiveExperiment": "rewardgp.experiments.active",
    "IRLExperiment": "rewardgp.experiments.irl",
    "IOCExperiment": "rewardgp.experiments.ioc",
    "RewardGP": "rewardgp.models",
    "DeepKernelRewardGP": "rewardgp.models",
    "MODELS": "rewardgp.models",
    "build_model": "rewardgp.models",
    "load_reward_model": "rewardgp.models.io",
    "save_reward_model": "rewardgp.models.io",
    "OutcomeLibrary": "rewardgp.acquisition",
    "select_query": "rewardgp.acquisition",
    "EpisodicREPS": "rewardgp.policy",
    "LinearGaussianPolicy": "rewardgp.policy",
    "EpisodicTask": "rewardgp.tasks.base",
    "Rollouts": "rewardgp.tasks.base",
    "ProgrammedExpert": "rewardgp.raters.expert",
    "RatingStore": "rewardgp.raters.store",
    "TabularMDP": "rewardgp.irl.mdp",
    "Demonstration": "rewardgp.irl.demonstrations",
    "maxent_irl": "rewardgp.irl.maxent",
    "mce_irl": "rewardgp.irl.maxent",
    "gpirl": "rewardgp.irl.gpirl",
    "GymTask": "rewardgp.tasks.gym",
    "AskTellConfig": "rewardgp.experiments.asktell",
    "AskTellSession": "rewardgp.experiments.asktell",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rewardgp' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])

"""Saving and loading a fitted reward model, so that it can start another run (reward transfer).

A file holds everything that rebuilds the model exactly: its class, its constructor's
configuration (kernel and feature-extractor modules included), its training outcomes and
ratings, and its state dict (hyperparameters, network weights, input and rating scaling).
:func:`load_reward_model` constructs the class on the training data with that
configuration and loads the state dict, so the loaded model's posterior equals the saved
one's to the last bit.

The configuration's modules are pickled (``torch.save``), so a file is loaded with
``weights_only=False``: load only files you wrote or trust, as with any pickle.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import torch

from rewardgp.logging import atomic_save
from rewardgp.models.deep_kernel import DeepKernelRewardGP
from rewardgp.models.gp import RewardGP, check_outcomes_and_ratings

FORMAT = "rewardgp.reward_model/1"
#: The classes a file may name (a file never names arbitrary code to construct).
MODEL_CLASSES: dict[str, type[RewardGP]] = {"RewardGP": RewardGP, "DeepKernelRewardGP": DeepKernelRewardGP}


def reward_model_state(model: RewardGP) -> dict[str, Any]:
    """What :func:`save_reward_model` writes, as a dictionary (tensors on the CPU)."""
    if not isinstance(model, RewardGP):
        raise ValueError(f"model must be a RewardGP; got {type(model).__name__}")
    name = type(model).__name__
    if MODEL_CLASSES.get(name) is not type(model):
        raise ValueError(f"only {tuple(MODEL_CLASSES)} can be saved; got {type(model).__qualname__}")
    config = {k: copy.deepcopy(v).cpu() if isinstance(v, torch.nn.Module) else v for k, v in model._config.items()}
    return {
        "format": FORMAT,
        "class": name,
        "config": config,
        "outcomes": model.outcomes.detach().cpu().clone(),
        "ratings": model.ratings.detach().cpu().clone(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
    }


def reward_model_from_state(state: dict[str, Any], *, device: torch.device | str | None = None) -> RewardGP:
    """Rebuild a model from :func:`reward_model_state`, on ``device`` (the CPU by default), in eval mode."""
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"not a saved reward model: expected format {FORMAT!r}; got {found!r}")
    name = state.get("class")
    if name not in MODEL_CLASSES:
        raise ValueError(f"the saved model's class must be one of {tuple(MODEL_CLASSES)}; got {name!r}")
    outcomes, ratings = check_outcomes_and_ratings(state["outcomes"], state["ratings"])
    device = torch.device(device) if device is not None else torch.device("cpu")
    config = {
        k: copy.deepcopy(v).to(device) if isinstance(v, torch.nn.Module) else v for k, v in state["config"].items()
    }
    model = MODEL_CLASSES[name](outcomes.to(device), ratings.to(device), **config)
    model.load_state_dict({k: v.to(device) for k, v in state["state_dict"].items()})
    model.eval()
    return model


def save_reward_model(model: RewardGP, path: str | os.PathLike) -> Path:
    """Write a fitted reward model to ``path`` (atomically); returns the path.

    Args:
        model: A :class:`~rewardgp.models.RewardGP` or :class:`~rewardgp.models.DeepKernelRewardGP`.
        path: The file to write (``.pt`` by convention).
    """
    return atomic_save(reward_model_state(model), path)


def load_reward_model(path: str | os.PathLike, *, device: torch.device | str | None = None) -> RewardGP:
    """Read a model written by :func:`save_reward_model`, rebuilt exactly, in eval mode.

    Args:
        path: The file.
        device: Where the model lives (the CPU by default).

    Raises:
        ValueError: The file does not exist or holds no saved reward model.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path must be a saved reward model file; {path} does not exist")
    state = torch.load(path, map_location="cpu", weights_only=False)
    return reward_model_from_state(state, device=device)

"""Saving and loading a fitted reward model, so that it can start another run (reward transfer).

A file holds only tensors and plain values: the format, how the model was built (its
:class:`~rewardgp.models.ModelSpec`: a registered factory's name and plain keyword
arguments), its class name, its training outcomes and ratings, and its state dict
(hyperparameters, network weights, input and rating scaling). It is read with
``torch.load(weights_only=True)``, which never runs code from the file, and the name is
looked up among the registered models only (:data:`~rewardgp.models.MODELS`; a file never
names an import path or code to run). :func:`load_reward_model` builds the model through
that factory on the training data and loads the state dict, so the loaded model's posterior
equals the saved one's to the last bit.

A model given its own modules (``RewardGP(o, r, covar_module=MyKernel())``) has no spec; it
is saved all the same, and loaded by passing the factory that builds the same modules:
``load_reward_model(path, factory=lambda o, r: RewardGP(o, r, covar_module=MyKernel()))``.
Registering the factory (``MODELS.register("mine")(factory)``) and building the model by
name (:func:`~rewardgp.models.build_model`) makes the file load without it.

Files of format 1 (written before the registry) pickled the model's modules. One of a
:class:`~rewardgp.models.RewardGP` with its default kernel holds plain values only and is
still read (as the model ``"gp"``); any other is refused, since reading it would run code.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import torch

from rewardgp.logging import CheckpointError, atomic_save, check_plain, safe_load
from rewardgp.models.gp import RewardGP, check_outcomes_and_ratings
from rewardgp.models.registry import MODELS, ModelFactory, ModelSpec, build

FORMAT = "rewardgp.reward_model/2"
#: The format before the registry: still read where it holds plain values only.
FORMAT_1 = "rewardgp.reward_model/1"
_WHAT = "a saved reward model"


def reward_model_state(model: RewardGP) -> dict[str, Any]:
    """What :func:`save_reward_model` writes, as a dictionary of tensors (on the CPU) and plain values.

    Raises:
        ValueError: ``model`` is not a :class:`~rewardgp.models.RewardGP`.
    """
    if not isinstance(model, RewardGP):
        raise ValueError(f"model must be a RewardGP; got {type(model).__name__}")
    spec = model.spec
    state = {
        "format": FORMAT,
        "model": None if spec is None else {"name": spec.name, "kwargs": dict(spec.kwargs)},
        "class": type(model).__qualname__,
        "outcomes": model.outcomes.detach().cpu().clone(),
        "ratings": model.ratings.detach().cpu().clone(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
    }
    check_plain(state, what=f"the state of a {type(model).__qualname__}")
    return state


def reward_model_from_state(
    state: dict[str, Any],
    *,
    device: torch.device | str | None = None,
    factory: ModelFactory | None = None,
) -> RewardGP:
    """Rebuild a model from :func:`reward_model_state`, on ``device`` (the CPU by default), in eval mode.

    Args:
        state: What :func:`reward_model_state` returned (or a file of it held).
        device: Where the model lives.
        factory: Builds the model instead of the factory registered under the saved name:
            ``factory(outcomes, ratings, **saved kwargs)``. Needed for a model saved without a
            registered name; the caller vouches for it (a file never names it).

    Raises:
        ValueError: ``state`` is no saved reward model, names an unregistered model (and no
            ``factory`` is given), or does not fit the model the factory builds.
    """
    if not isinstance(state, dict) or state.get("format") not in (FORMAT, FORMAT_1):
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"not a saved reward model: expected format {FORMAT!r}; got {found!r}")
    if state["format"] == FORMAT_1:
        state = _from_format_1(state)
    missing = [k for k in ("model", "class", "outcomes", "ratings", "state_dict") if k not in state]
    if missing:
        raise ValueError(f"not a saved reward model: it lacks {missing}")
    spec = _spec(state["model"])
    if factory is None:
        factory = _registered(spec, state["class"])
    outcomes, ratings = check_outcomes_and_ratings(state["outcomes"], state["ratings"])
    device = torch.device(device) if device is not None else torch.device("cpu")
    model = build(factory, spec, outcomes.to(device), ratings.to(device))
    if type(model).__qualname__ != state["class"]:
        raise ValueError(f"the saved model is a {state['class']}; its factory built a {type(model).__qualname__}")
    try:
        model.load_state_dict({k: v.to(device) for k, v in state["state_dict"].items()})
    except RuntimeError as err:
        raise ValueError(
            f"the saved state does not fit the {type(model).__qualname__} its factory built: {str(err).strip()}"
        ) from None
    model.eval()
    return model


def _spec(record: Any) -> ModelSpec | None:
    if record is None:
        return None
    if not isinstance(record, dict) or not isinstance(record.get("name"), str):
        raise ValueError(f"not a saved reward model: its model must be {{'name': str, 'kwargs': dict}}; got {record!r}")
    return ModelSpec(record["name"], record.get("kwargs", {}))


def _registered(spec: ModelSpec | None, cls: str) -> ModelFactory:
    """The registered factory of ``spec``'s name (never an import path: the name comes from a file)."""
    if spec is None:
        raise ValueError(
            f"the saved {cls} was built with its own modules and has no registered name; load it with "
            f"load_reward_model(path, factory=f), f(outcomes, ratings) building the same modules, or build "
            f"models by name (MODELS.register('mine')(f), build_model('mine', ...)) so that files name them"
        )
    if spec.name not in MODELS and ":" in spec.name:
        raise ValueError(
            f"the saved model names the import path {spec.name!r}, which a file is never trusted to run; pass "
            f"load_reward_model(path, factory=factory), or register the factory (MODELS.register('mine')(factory)) "
            f"and build the model by that name"
        )
    if spec.name not in MODELS:
        raise ValueError(
            f"the saved model is {spec.name!r}, which is not a registered reward model (registered: "
            f"{MODELS.names()}); register its factory first (MODELS.register({spec.name!r})(factory)) or pass "
            f"load_reward_model(path, factory=factory)"
        )
    return MODELS.get(spec.name)


def _from_format_1(state: dict[str, Any]) -> dict[str, Any]:
    """A format-1 state of a default-kernel RewardGP as a format-2 one (the model ``"gp"``)."""
    config = state.get("config")
    if state.get("class") != "RewardGP" or not isinstance(config, dict) or config.get("covar_module") is not None:
        raise ValueError(_FORMAT_1_REFUSED)
    kwargs = {k: config[k] for k in ("ard", "priors", "noise_lower", "normalize_inputs") if k in config}
    return {**state, "format": FORMAT, "model": {"name": "gp", "kwargs": kwargs}}


_FORMAT_1_REFUSED = (
    f"it was written by an older rewardgp ({FORMAT_1!r}) with its modules pickled, and reading those would run "
    f"code from the file; if you trust it, rebuild the model from torch.load(path, weights_only=False) with "
    f"build_model(...) and model.load_state_dict(state['state_dict']), then save it again with save_reward_model"
)


def save_reward_model(model: RewardGP, path: str | os.PathLike) -> Path:
    """Write a fitted reward model to ``path`` (atomically); returns the path.

    Args:
        model: A :class:`~rewardgp.models.RewardGP` (or a subclass). One built by name
            (:func:`~rewardgp.models.build_model`, or with its default parts) loads by that name;
            one given its own modules loads with ``load_reward_model(path, factory=...)``.
        path: The file to write (``.pt`` by convention).
    """
    return atomic_save(reward_model_state(model), path)


def load_reward_model(
    path: str | os.PathLike,
    *,
    device: torch.device | str | None = None,
    factory: ModelFactory | None = None,
) -> RewardGP:
    """Read a model written by :func:`save_reward_model`, rebuilt exactly, in eval mode.

    The file is read without running code from it (``torch.load(weights_only=True)``) and the
    model built by the factory registered under its saved name, or by ``factory``.

    Args:
        path: The file.
        device: Where the model lives (the CPU by default).
        factory: ``(outcomes, ratings, **saved kwargs) -> RewardGP``, for a model saved without
            a registered name (see :func:`reward_model_from_state`).

    Raises:
        ValueError: The file does not exist, holds no saved reward model, or names an
            unregistered model.
        CheckpointError: The file is corrupt, not a torch file, or would run code to load
            (a subclass of ``ValueError``).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path must be a saved reward model file; {path} does not exist")
    try:
        state = safe_load(path, what=_WHAT, map_location="cpu")
    except CheckpointError:
        if _names_format_1(path):
            raise CheckpointError(f"{path} is not loaded: {_FORMAT_1_REFUSED}") from None
        raise
    try:
        return reward_model_from_state(state, device=device, factory=factory)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def _names_format_1(path: Path) -> bool:
    """Whether the torch file's pickle holds the format-1 tag (read as bytes, never unpickled)."""
    try:
        with zipfile.ZipFile(path) as archive:
            name = next((n for n in archive.namelist() if n.endswith("/data.pkl")), None)
            return name is not None and FORMAT_1.encode() in archive.read(name)
    except (zipfile.BadZipFile, OSError):
        return False

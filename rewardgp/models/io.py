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

A :class:`~rewardgp.models.feedback_gp.FeedbackGP` (ratings, bounded ratings, comparisons) is
saved in its own format, :data:`FEEDBACK_FORMAT`: its points, its feedback as tensors and plain
values, the keyword arguments it was built with, its state dict and its Laplace posterior as
computed (mode and solves), so that the loaded model's posterior equals the saved one's without a
new mode search. One given its own kernel or input transform loads with
``load_reward_model(path, factory=lambda points, **feedback: FeedbackGP(points, covar_module=..., **feedback))``.

Files of format 1 (written before the registry) pickled the model's modules. One of a
:class:`~rewardgp.models.RewardGP` with its default kernel holds plain values only and is
still read (as the model ``"gp"``); any other is refused, since reading it would run code.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from rewardgp.logging import CheckpointError, atomic_save, check_plain, safe_load
from rewardgp.models.feedback_gp import BoundedRatings, Comparisons, FeedbackGP, Ratings
from rewardgp.models.gp import RewardGP, check_outcomes_and_ratings
from rewardgp.models.registry import MODELS, ModelFactory, ModelSpec, build

FORMAT = "rewardgp.reward_model/2"
#: The format of a saved :class:`~rewardgp.models.feedback_gp.FeedbackGP`.
FEEDBACK_FORMAT = "rewardgp.feedback_model/1"
#: The format before the registry: still read where it holds plain values only.
FORMAT_1 = "rewardgp.reward_model/1"
_WHAT = "a saved reward model"


def saveable(model: object) -> bool:
    """Whether :func:`save_reward_model` writes ``model`` to a file that :func:`load_reward_model`
    reads without a factory: a :class:`~rewardgp.models.RewardGP` built by a registered name, or
    a :class:`~rewardgp.models.feedback_gp.FeedbackGP` with its default kernel and input scaling."""
    if isinstance(model, FeedbackGP):
        return not model.own_modules
    return isinstance(model, RewardGP) and model.spec is not None


def reward_model_state(model: RewardGP | FeedbackGP) -> dict[str, Any]:
    """What :func:`save_reward_model` writes, as a dictionary of tensors (on the CPU) and plain values.

    Raises:
        ValueError: ``model`` is neither a :class:`~rewardgp.models.RewardGP` nor a
            :class:`~rewardgp.models.feedback_gp.FeedbackGP`.
    """
    if isinstance(model, FeedbackGP):
        return _feedback_model_state(model)
    if not isinstance(model, RewardGP):
        raise ValueError(f"model must be a RewardGP or a FeedbackGP; got {type(model).__name__}")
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
    factory: ModelFactory | Callable[..., FeedbackGP] | None = None,
) -> RewardGP | FeedbackGP:
    """Rebuild a model from :func:`reward_model_state`, on ``device`` (the CPU by default), in eval mode
    (a RewardGP; a FeedbackGP has one posterior in either mode).

    Args:
        state: What :func:`reward_model_state` returned (or a file of it held).
        device: Where the model lives.
        factory: Builds the model instead of the factory registered under the saved name:
            ``factory(outcomes, ratings, **saved kwargs)``. Needed for a model saved without a
            registered name; the caller vouches for it (a file never names it). For a saved
            FeedbackGP given its own modules, ``factory(points, ratings=, bounded=, comparisons=)``.

    Raises:
        ValueError: ``state`` is no saved reward model, names an unregistered model (and no
            ``factory`` is given), or does not fit the model the factory builds.
    """
    if isinstance(state, dict) and state.get("format") == FEEDBACK_FORMAT:
        return _feedback_model_from_state(state, device=device, factory=factory)
    if not isinstance(state, dict) or state.get("format") not in (FORMAT, FORMAT_1):
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"not a saved reward model: expected format {FORMAT!r} or {FEEDBACK_FORMAT!r}; got {found!r}")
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


_FEEDBACK_KEYS = ("points", "feedback", "options", "own_modules", "state_dict", "posterior")
#: The keyword arguments of a FeedbackGP a file may hold (plain values; its modules are code).
_FEEDBACK_OPTIONS = (
    "normalize_inputs",
    "rating_noise",
    "comparison_noise",
    "learn_comparison_noise",
    "priors",
    "noise_lower",
    "ard",
)


def _feedback_model_state(model: FeedbackGP) -> dict[str, Any]:
    """A FeedbackGP's :func:`reward_model_state`: points, feedback, options, state dict, posterior."""

    def cpu(value: Any, dtype: torch.dtype | None = None) -> Tensor:
        return torch.as_tensor(value, dtype=dtype).detach().cpu().clone()

    records: dict[str, Any] = {}
    for name, given in model.feedback.items():
        if given is None:
            records[name] = None
        elif isinstance(given, Comparisons):
            ties = None if given.ties is None else cpu(given.ties, torch.bool)
            records[name] = {"pairs": cpu(given.pairs, torch.long), "ties": ties}
        else:
            record = {"indices": cpu(given.indices, torch.long), "values": cpu(given.values, model.points.dtype)}
            if isinstance(given, BoundedRatings):
                step = None if given.step is None else float(given.step)
                record.update(low=float(given.low), high=float(given.high), step=step)
            records[name] = record
    options = model.options
    state = {
        "format": FEEDBACK_FORMAT,
        "class": type(model).__qualname__,
        "points": cpu(model.points),
        "feedback": records,
        "options": {k: options[k] for k in _FEEDBACK_OPTIONS},
        "own_modules": model.own_modules,
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "posterior": {
            k: (v.detach().cpu().clone() if isinstance(v, Tensor) else v)
            for k, v in model.checkpoint().items()
            if k != "parameters"
        },
    }
    check_plain(state, what=f"the state of a {type(model).__qualname__}")
    return state


def _feedback_model_from_state(
    state: dict[str, Any], *, device: torch.device | str | None, factory: Callable[..., FeedbackGP] | None
) -> FeedbackGP:
    """A FeedbackGP rebuilt from :func:`_feedback_model_state`: built on its feedback (with its
    options, or by ``factory``), its state dict loaded and its posterior restored as saved."""
    missing = [k for k in _FEEDBACK_KEYS if k not in state]
    if missing:
        raise ValueError(f"not a saved feedback model: it lacks {missing}")
    options = state["options"]
    if not isinstance(options, dict) or set(options) - set(_FEEDBACK_OPTIONS):
        raise ValueError(
            f"not a saved feedback model: its options must be some of {_FEEDBACK_OPTIONS}; got {options!r}"
        )
    if state["own_modules"] and factory is None:
        raise ValueError(
            f"the saved {state.get('class')} was built with its own kernel or input transform, which a file does not "
            "hold; load it with load_reward_model(path, factory=f), f(points, ratings=, bounded=, comparisons=) "
            "building the same modules"
        )
    device = torch.device(device) if device is not None else torch.device("cpu")
    points = state["points"]
    if not isinstance(points, Tensor) or points.dim() != 2 or not points.is_floating_point():
        raise ValueError(f"not a saved feedback model: points must be an n x d float tensor; got {points!r:.80}")
    points = points.to(device)
    feedback = _feedback_of(state["feedback"], device=device)
    try:
        model = factory(points, **feedback) if factory is not None else FeedbackGP(points, **feedback, **options)
    except (TypeError, ValueError) as err:
        raise ValueError(f"the saved feedback does not make a FeedbackGP: {err}") from None
    if type(model).__qualname__ != state["class"]:
        raise ValueError(f"the saved model is a {state['class']}; its factory built a {type(model).__qualname__}")
    posterior = _posterior_of(state["posterior"], n=points.shape[0], like=points)
    try:
        model.load_state_dict({k: v.to(device) for k, v in state["state_dict"].items()})
    except (RuntimeError, AttributeError) as err:
        raise ValueError(
            f"the saved state does not fit the {type(model).__qualname__} it describes: {str(err).strip()}"
        ) from None
    # No eval(): a FeedbackGP's posterior is the same in either mode (BoTorch's eval would warn
    # that it has no train_inputs to transform).
    model.load_checkpoint({"parameters": {n: p.detach() for n, p in model.named_parameters()}, **posterior})
    return model


def _feedback_of(records: Any, *, device: torch.device) -> dict[str, Any]:
    """The ``ratings``, ``bounded`` and ``comparisons`` keyword arguments a file's records describe."""
    if not isinstance(records, dict) or set(records) != {"ratings", "bounded", "comparisons"}:
        raise ValueError(
            f"not a saved feedback model: its feedback must be ratings, bounded, comparisons; got {records!r:.80}"
        )

    def tensor(record: dict[str, Any], key: str) -> Tensor:
        value = record.get(key) if isinstance(record, dict) else None
        if not isinstance(value, Tensor):
            raise ValueError(f"not a saved feedback model: its feedback's {key} must be a tensor; got {value!r:.80}")
        return value.to(device)

    feedback: dict[str, Any] = {}
    if records["ratings"] is not None:
        feedback["ratings"] = Ratings(tensor(records["ratings"], "indices"), tensor(records["ratings"], "values"))
    if records["bounded"] is not None:
        r = records["bounded"]
        feedback["bounded"] = BoundedRatings(
            tensor(r, "indices"), tensor(r, "values"), low=r.get("low"), high=r.get("high"), step=r.get("step")
        )
    if records["comparisons"] is not None:
        r = records["comparisons"]
        ties = r.get("ties") if isinstance(r, dict) else None
        feedback["comparisons"] = Comparisons(tensor(r, "pairs"), ties=None if ties is None else tensor(r, "ties"))
    return feedback


def _posterior_of(record: Any, *, n: int, like: Tensor) -> dict[str, Tensor | None]:
    """The saved Laplace posterior (``mode``, ``u``, ``a``, ``P``), checked: shapes of ``n`` points, finite."""
    shapes = {"mode": (n,), "u": (n,), "a": (n,), "P": (n, n)}
    if not isinstance(record, dict) or set(record) != set(shapes):
        raise ValueError(f"not a saved feedback model: its posterior must hold {sorted(shapes)}")
    out: dict[str, Tensor | None] = {}
    for key, shape in shapes.items():
        value = record[key]
        if value is None and key == "mode":
            out[key] = None
            continue
        if not isinstance(value, Tensor) or tuple(value.shape) != shape or not bool(torch.isfinite(value).all()):
            got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
            raise ValueError(f"not a saved feedback model: its posterior's {key} must be {shape} finite; got {got}")
        out[key] = value.to(like)
    return out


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


def save_reward_model(model: RewardGP | FeedbackGP, path: str | os.PathLike) -> Path:
    """Write a fitted reward model to ``path`` (atomically); returns the path.

    Args:
        model: A :class:`~rewardgp.models.RewardGP` (or a subclass). One built by name
            (:func:`~rewardgp.models.build_model`, or with its default parts) loads by that name;
            one given its own modules loads with ``load_reward_model(path, factory=...)``. Or a
            :class:`~rewardgp.models.feedback_gp.FeedbackGP` (see the module's docstring).
        path: The file to write (``.pt`` by convention).
    """
    return atomic_save(reward_model_state(model), path)


def load_reward_model(
    path: str | os.PathLike,
    *,
    device: torch.device | str | None = None,
    factory: ModelFactory | Callable[..., FeedbackGP] | None = None,
) -> RewardGP | FeedbackGP:
    """Read a model written by :func:`save_reward_model`, rebuilt exactly, in eval mode.

    The file is read without running code from it (``torch.load(weights_only=True)``) and the
    model built by the factory registered under its saved name, or by ``factory``.

    Args:
        path: The file.
        device: Where the model lives (the CPU by default).
        factory: ``(outcomes, ratings, **saved kwargs) -> RewardGP``, for a model saved without
            a registered name (a FeedbackGP's: see :func:`reward_model_from_state`).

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

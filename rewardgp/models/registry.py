"""Reward models by name: a registry of factories with plain keyword arguments.

A factory is ``(outcomes, ratings, **kwargs) -> RewardGP`` whose keyword arguments are plain
values (str, int, float, bool, None and lists or dicts of them), so that a configuration can
name a model (``model="matern", model_kwargs={"nu": 1.5}``) and a saved model can record how
it was built without pickling modules. The built-in names are registered next to their
classes: ``"gp"`` and ``"matern"`` in :mod:`rewardgp.models.gp`, ``"deep_kernel"`` in
:mod:`rewardgp.models.deep_kernel`, ``"deep_sequence"`` and ``"deep_sequence_pretrained"``
(deep kernels over raw recordings, the second also learning from the library's unrated
outcomes) in :mod:`rewardgp.models.sequence`. Your own model is registered the same way::

    @MODELS.register("mine", help="RewardGP with my kernel")
    def mine(outcomes, ratings, *, period: float = 1.0) -> RewardGP:
        return RewardGP(outcomes, ratings, covar_module=MyKernel(period))

:func:`build_model` builds a model by name and records its :class:`ModelSpec` on it
(``model.spec``); refits keep it, and :func:`rewardgp.models.io.save_reward_model` writes it.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from torch import Tensor

from rewardgp._registry import Registry

if TYPE_CHECKING:
    from rewardgp.models.gp import RewardGP


class ModelFactory(Protocol):
    """``(outcomes n x d, ratings n, **plain kwargs) -> RewardGP``, an unfitted reward model."""

    def __call__(self, outcomes: Tensor, ratings: Tensor, /, **kwargs: Any) -> RewardGP: ...


#: Reward model factories by name.
MODELS: Registry[ModelFactory] = Registry("reward model")


def _plain(value: Any, where: str) -> Any:
    """``value`` with tuples as lists, or a ``ValueError`` naming the first value that is not plain."""
    if value is None or type(value) in (str, int, float, bool):
        return value
    if type(value) in (list, tuple):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if type(value) is dict:
        for key in value:
            if type(key) is not str:
                raise ValueError(f"{where} must have str keys; got {key!r}")
        return {k: _plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    raise ValueError(
        f"{where} must be a plain value (str, int, float, bool, None, or a list or dict of them); "
        f"got a {type(value).__qualname__}: pass modules through a registered factory instead"
    )


@dataclass(frozen=True)
class ModelSpec:
    """How a reward model was built: a factory's name and its plain keyword arguments.

    Attributes:
        name: A name registered in :data:`MODELS` (or, from a configuration, an import
            path ``module:attribute`` of a factory).
        kwargs: The factory's keyword arguments: plain values only (tuples become lists).
    """

    name: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a reward model name must be a non-empty str; got {self.name!r}")
        if not isinstance(self.kwargs, Mapping):
            raise ValueError(f"model kwargs must be a mapping; got {type(self.kwargs).__name__}")
        kwargs = {}
        for key, value in self.kwargs.items():
            if type(key) is not str:
                raise ValueError(f"reward model {self.name!r}: argument names must be str; got {key!r}")
            if key in ("outcomes", "ratings"):
                raise ValueError(f"reward model {self.name!r}: {key} are the data, not a keyword argument")
            kwargs[key] = _plain(value, f"reward model {self.name!r}: {key}")
        object.__setattr__(self, "kwargs", kwargs)

    def build(self, outcomes: Tensor, ratings: Tensor) -> RewardGP:
        """:func:`build_model` with this name and these keyword arguments."""
        return build_model(self.name, outcomes, ratings, **self.kwargs)


def build(factory: ModelFactory, spec: ModelSpec | None, outcomes: Tensor, ratings: Tensor) -> RewardGP:
    """Call ``factory`` with ``spec``'s keyword arguments and record both on the model.

    The factory is given, never looked up here: loading a file resolves names through the
    registry only (:mod:`rewardgp.models.io`), a configuration through :func:`build_model`.

    Raises:
        ValueError: The keyword arguments do not fit the factory's signature, or it returned
            something that is not a :class:`~rewardgp.models.RewardGP`.
    """
    from rewardgp.models.gp import RewardGP  # not at the top: gp imports this module

    label = f"reward model {spec.name!r}" if spec is not None else "the reward model factory"
    kwargs = dict(spec.kwargs) if spec is not None else {}
    try:
        inspect.signature(factory).bind(outcomes, ratings, **kwargs)
    except TypeError as err:
        raise ValueError(f"{label} does not take {kwargs}: {err}; its signature is {_signature(factory)}") from None
    except ValueError:  # no signature to inspect (a builtin); the call itself will tell
        pass
    model = factory(outcomes, ratings, **kwargs)
    if not isinstance(model, RewardGP):
        raise ValueError(f"{label} must return a RewardGP; its factory returned a {type(model).__qualname__}")
    if spec is not None:
        model.spec = spec
        model._factory = factory
    return model


def _signature(factory: ModelFactory) -> str:
    try:
        return str(inspect.signature(factory))
    except ValueError:
        return "(unknown)"


def build_model(name: str, outcomes: Tensor, ratings: Tensor, /, **kwargs: Any) -> RewardGP:
    """An unfitted reward model built by the factory registered as ``name``.

    The model records ``ModelSpec(name, kwargs)`` as ``model.spec``; :meth:`RewardGP.refit`,
    :meth:`~RewardGP.new_like` and :meth:`~RewardGP.with_data` build through the same factory,
    and :func:`~rewardgp.models.io.save_reward_model` saves the spec instead of any module.

    Example:
        >>> model = build_model("matern", outcomes, ratings, nu=1.5, ard=True).fit()

    Args:
        name: A name in :data:`MODELS` (``MODELS.describe()`` lists them), or the import path
            ``module:attribute`` of a factory (what a person typed; a file's names are
            resolved through the registry only).
        outcomes: ``n x d`` outcome features.
        ratings: ``n`` ratings.
        **kwargs: The factory's keyword arguments, plain values only.

    Raises:
        ValueError: An unknown name, keyword arguments that are not plain or that the factory
            does not take, or a factory that returns no ``RewardGP``.
    """
    spec = ModelSpec(name, kwargs)
    return build(MODELS.get(name), spec, outcomes, ratings)

"""Acquisition functions, BoTorch's, evaluated on a discrete set of outcomes.

Daniel et al. 2014 use PI, EI and UCB over the library of observed outcomes; a new
acquisition function is any BoTorch :class:`~botorch.acquisition.AcquisitionFunction`.

A run holds an :class:`Acquisition`: what builds the acquisition function of each selection
step from the model of that step (and, for GP-Hedge, learns from the model refitted after
each rating). The names a run can be given are the registry
:data:`rewardgp.acquisition.registry.ACQUISITIONS`.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from typing import Any

import torch
from botorch.acquisition import AcquisitionFunction
from botorch.acquisition.analytic import (
    ExpectedImprovement,
    LogExpectedImprovement,
    LogProbabilityOfImprovement,
    ProbabilityOfImprovement,
    UpperConfidenceBound,
)
from botorch.exceptions.warnings import NumericsWarning
from botorch.models.model import Model
from torch import Tensor

from rewardgp.models.gp import exact_solves

#: Builds an acquisition function from a model and the incumbent value ``best_f``.
AcquisitionFactory = Callable[[Model, Tensor], AcquisitionFunction]

#: Maps ``b x n`` reward hypotheses for the batch to ``b x n`` normalised policy-update
#: weights, one row each (e.g. REPS's :func:`~rewardgp.policy.reps_weights_batch`).
WeightsFn = Callable[[Tensor], Tensor]


def _expected_improvement(model: Model, best_f: Tensor, beta: float) -> AcquisitionFunction:
    # BoTorch's advice to prefer the log form is about gradient-based optimisation on a box.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericsWarning)
        return ExpectedImprovement(model, best_f=best_f)


#: BoTorch's analytic acquisition functions by name, each built from ``(model, best_f, beta)``.
_ANALYTIC: dict[str, Callable[[Model, Tensor, float], AcquisitionFunction]] = {
    "pi": lambda model, best_f, beta: ProbabilityOfImprovement(model, best_f=best_f),
    "log_pi": lambda model, best_f, beta: LogProbabilityOfImprovement(model, best_f=best_f),
    "ei": _expected_improvement,
    "log_ei": lambda model, best_f, beta: LogExpectedImprovement(model, best_f=best_f),
    "ucb": lambda model, best_f, beta: UpperConfidenceBound(model, beta=beta),
}


def acquisition_factory(name: str, *, beta: float = 2.0) -> AcquisitionFactory:
    """A factory for one of BoTorch's analytic acquisition functions, by name.

    The plain PI and EI of the paper are kept (BoTorch recommends the log forms for
    gradient-based optimisation on a continuous box; here they rank a discrete set, and
    their log forms are available as ``log_pi`` and ``log_ei``).

    Args:
        name: ``pi``, ``log_pi``, ``ei``, ``log_ei`` or ``ucb``.
        beta: UCB's ``beta`` in ``mu + sqrt(beta) sigma`` (``>= 0``).
    """
    if name not in _ANALYTIC:
        raise ValueError(f"an analytic acquisition must be one of {tuple(_ANALYTIC)}; got {name!r}")
    if beta < 0:
        raise ValueError(f"beta must be >= 0; got {beta}")
    build = _ANALYTIC[name]
    return lambda model, best_f: build(model, best_f, beta)


class RandomScores(AcquisitionFunction):
    """The random baseline: i.i.d. uniform scores, so the argmax is a uniformly random candidate."""

    def __init__(self, model: Model, *, generator: torch.Generator | None = None) -> None:
        """Scores that ignore the model.

        Args:
            model: The reward model (kept, as every BoTorch acquisition function keeps it).
            generator: The source of the scores (CPU); ``None``: torch's global one.
        """
        super().__init__(model)
        self.generator = generator

    def forward(self, X: Tensor) -> Tensor:
        """``b`` scores, uniform on ``[0, 1)``, for ``b x q x d`` inputs ``X``."""
        return torch.rand(X.shape[0], generator=self.generator, dtype=X.dtype).to(X.device)


class Acquisition(ABC):
    """What a run holds to choose its questions: it builds each selection step's acquisition function.

    Not a BoTorch acquisition function itself: most acquisitions build a fresh one from the
    model of the step (:class:`FactoryAcquisition`); GP-Hedge keeps gains between steps and
    learns from each refitted model (:meth:`update`); EPD needs the batch the policy update
    weighs.
    """

    @abstractmethod
    def __call__(
        self,
        model: Model,
        best_f: Tensor,
        *,
        candidates: Tensor | None = None,
        batch: Tensor | None = None,
        weights_fn: WeightsFn | None = None,
    ) -> AcquisitionFunction:
        """The acquisition function of one selection step.

        Args:
            model: The reward model, fitted to the ratings so far.
            best_f: The incumbent, a scalar (:func:`incumbent`).
            candidates: ``m x d`` outcomes the question is chosen among (GP-Hedge's arms
                nominate among them).
            batch: ``n x d`` outcomes the next policy update weighs (EPD's).
            weights_fn: The policy update's weighting of ``b x n`` rewards of ``batch`` (EPD's).
        """

    def update(self, model: Model) -> Tensor | None:
        """Learn from ``model``, refitted after a new rating; by default nothing is learnt."""
        return None

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps (by default nothing; a generator is the caller's)."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:  # noqa: B027 (by default nothing to restore)
        """Restore what :meth:`state_dict` saved."""


class FactoryAcquisition(Acquisition):
    """An acquisition function built afresh at each step from the model and ``best_f``."""

    def __init__(self, factory: AcquisitionFactory) -> None:
        """Wrap a factory.

        Args:
            factory: ``(model, best_f) -> AcquisitionFunction``, any BoTorch acquisition
                function of ``b x 1 x d`` outcomes, e.g. :func:`acquisition_factory` or your own.
        """
        if not callable(factory):
            raise TypeError(f"an acquisition factory must be callable as (model, best_f); got {type(factory).__name__}")
        self.factory = factory

    def __call__(
        self,
        model: Model,
        best_f: Tensor,
        *,
        candidates: Tensor | None = None,
        batch: Tensor | None = None,
        weights_fn: WeightsFn | None = None,
    ) -> AcquisitionFunction:
        function = self.factory(model, best_f)
        if not isinstance(function, AcquisitionFunction):
            raise TypeError(
                f"the acquisition factory {self.factory!r} returned a {type(function).__name__}, "
                "not a BoTorch AcquisitionFunction"
            )
        return function


def incumbent(model: Model, rated_outcomes: Tensor) -> Tensor:
    """``best_f``: the largest posterior mean over the rated outcomes ``n x d``.

    With noisy ratings the best *rating* is an optimistic incumbent; the best posterior
    mean at a rated outcome is the usual noisy-BO choice.
    """
    with torch.no_grad():
        return model.posterior(rated_outcomes).mean.max()


def evaluate_on(acquisition: AcquisitionFunction, outcomes: Tensor, *, chunk: int = 4096) -> Tensor:
    """The acquisition's value at each of ``m x d`` outcomes (``q = 1``); returns ``m``."""
    values = []
    with torch.no_grad(), exact_solves():
        for start in range(0, outcomes.shape[0], chunk):
            values.append(acquisition(outcomes[start : start + chunk].unsqueeze(-2)))
    return torch.cat(values)

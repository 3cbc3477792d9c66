"""Acquisition functions by name, BoTorch's, evaluated on a discrete set of outcomes.

Daniel et al. 2014 use PI, EI and UCB over the library of observed outcomes; a new
acquisition function is any BoTorch :class:`~botorch.acquisition.AcquisitionFunction`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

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

ACQUISITIONS = ("pi", "log_pi", "ei", "log_ei", "ucb")


def acquisition_factory(name: str, *, beta: float = 2.0) -> AcquisitionFactory:
    """A factory for one of BoTorch's analytic acquisition functions, by name.

    The plain PI and EI of the paper are kept (BoTorch recommends the log forms for
    gradient-based optimisation on a continuous box; here they rank a discrete set, and
    their log forms are available as ``log_pi`` and ``log_ei``).

    Args:
        name: ``pi``, ``log_pi``, ``ei``, ``log_ei`` or ``ucb``.
        beta: UCB's ``beta`` in ``mu + sqrt(beta) sigma``.
    """
    if name == "pi":
        return lambda model, best_f: ProbabilityOfImprovement(model, best_f=best_f)
    if name == "log_pi":
        return lambda model, best_f: LogProbabilityOfImprovement(model, best_f=best_f)
    if name == "ei":
        return _quiet(lambda model, best_f: ExpectedImprovement(model, best_f=best_f))
    if name == "log_ei":
        return lambda model, best_f: LogExpectedImprovement(model, best_f=best_f)
    if name == "ucb":
        if beta < 0:
            raise ValueError(f"beta must be >= 0; got {beta}")
        return lambda model, best_f: UpperConfidenceBound(model, beta=beta)
    raise ValueError(f"acquisition must be one of {ACQUISITIONS}; got {name!r}")


def _quiet(factory: AcquisitionFactory) -> AcquisitionFactory:
    """Silence BoTorch's advice to prefer the log form, which is about continuous optimisation."""

    def build(model: Model, best_f: Tensor) -> AcquisitionFunction:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericsWarning)
            return factory(model, best_f)

    return build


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

"""The one list of acquisition names: a registry of builders.

Each name maps to a builder ``(options) -> Acquisition`` (:class:`AcquisitionOptions` carries
the settings some of them use); :func:`make_acquisition` builds one by name, or wraps your own
factory ``(model, best_f) -> AcquisitionFunction`` named by its import path
(``mypkg.acq:make``). A new named acquisition is registered here like the built-in ones:
``ACQUISITIONS.register("mine", help="...")(lambda options: FactoryAcquisition(make))``.

The loop's modes (rate every rollout, ask about a random candidate, update on the true
reward) are not acquisition functions and are not here. This module sits beside
``functions.py`` rather than in it because GP-Hedge's arms come from ``functions.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from rewardgp._registry import Registry
from rewardgp.acquisition.epd import EPDAcquisition
from rewardgp.acquisition.functions import Acquisition, AcquisitionFactory, FactoryAcquisition, acquisition_factory
from rewardgp.acquisition.hedge import GPHedge


@dataclass(frozen=True)
class AcquisitionOptions:
    """The settings a built-in acquisition may use; each uses only its own.

    Attributes:
        beta: UCB's ``beta`` in ``mu + sqrt(beta) sigma`` (``ucb`` and GP-Hedge's UCB arm).
        eta: GP-Hedge's learning rate.
        generator: GP-Hedge's source of randomness for drawing an arm.
    """

    beta: float = 2.0
    eta: float = 1.0
    generator: torch.Generator | None = None


#: Builds a run's :class:`~rewardgp.acquisition.functions.Acquisition` from the options.
AcquisitionBuilder = Callable[[AcquisitionOptions], Acquisition]

#: Every acquisition a run can be given by name.
ACQUISITIONS: Registry[AcquisitionBuilder] = Registry("acquisition")

# An import path names a factory (model, best_f) -> AcquisitionFunction, not a builder: another kind.
_FACTORIES: Registry[AcquisitionFactory] = Registry("acquisition")


def _analytic(name: str) -> AcquisitionBuilder:
    def build(options: AcquisitionOptions) -> Acquisition:
        return FactoryAcquisition(acquisition_factory(name, beta=options.beta))

    return build


ACQUISITIONS.register("pi", help="probability of improvement (Daniel et al. 2014)")(_analytic("pi"))
ACQUISITIONS.register("log_pi", help="the log of PI")(_analytic("log_pi"))
ACQUISITIONS.register("ei", help="expected improvement (Daniel et al. 2014)")(_analytic("ei"))
ACQUISITIONS.register("log_ei", help="the log of EI (Ament et al. 2023)")(_analytic("log_ei"))
ACQUISITIONS.register("ucb", help="upper confidence bound mu + sqrt(beta) sigma (Daniel et al. 2014)")(_analytic("ucb"))


@ACQUISITIONS.register("hedge", help="GP-Hedge over PI, EI and UCB (Hoffman et al. 2011)")
def _hedge(options: AcquisitionOptions) -> Acquisition:
    arms = {name: acquisition_factory(name, beta=options.beta) for name in ("pi", "ei", "ucb")}
    return GPHedge(arms, eta=options.eta, generator=options.generator)


@ACQUISITIONS.register("epd", help="expected policy divergence (Daniel et al. 2015)")
def _epd(options: AcquisitionOptions) -> Acquisition:
    return EPDAcquisition()


def make_acquisition(
    name: str, *, beta: float = 2.0, eta: float = 1.0, generator: torch.Generator | None = None
) -> Acquisition:
    """The acquisition registered as ``name``, or your own factory at an import path.

    Args:
        name: One of :data:`ACQUISITIONS` (``ACQUISITIONS.names()``), or the import path
            ``module:attribute`` of a factory ``(model, best_f) -> AcquisitionFunction``.
        beta: UCB's ``beta`` (``ucb`` and GP-Hedge's UCB arm).
        eta: GP-Hedge's learning rate.
        generator: GP-Hedge's source of randomness.

    Raises:
        ValueError: ``name`` is neither registered nor an importable path (the message
            lists the names).
        TypeError: The object at the import path is not callable.
    """
    if name in ACQUISITIONS or ":" not in name:
        return ACQUISITIONS.get(name)(AcquisitionOptions(beta=beta, eta=eta, generator=generator))
    return FactoryAcquisition(_FACTORIES.get(name))

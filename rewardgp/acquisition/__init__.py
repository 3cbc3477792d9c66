"""Query selection over the library of observed outcomes (Daniel et al. 2014, Table I)."""

from rewardgp.acquisition.epd import EPDAcquisition, ExpectedPolicyDivergence, weights_kl
from rewardgp.acquisition.functions import (
    Acquisition,
    AcquisitionFactory,
    FactoryAcquisition,
    RandomScores,
    WeightsFn,
    acquisition_factory,
    evaluate_on,
    incumbent,
)
from rewardgp.acquisition.hedge import GPHedge
from rewardgp.acquisition.library import OutcomeLibrary
from rewardgp.acquisition.registry import ACQUISITIONS, AcquisitionBuilder, AcquisitionOptions, make_acquisition
from rewardgp.acquisition.selection import Nominee, Selection, select_query

__all__ = [
    "ACQUISITIONS",
    "Acquisition",
    "AcquisitionBuilder",
    "AcquisitionFactory",
    "AcquisitionOptions",
    "EPDAcquisition",
    "ExpectedPolicyDivergence",
    "FactoryAcquisition",
    "GPHedge",
    "Nominee",
    "OutcomeLibrary",
    "RandomScores",
    "Selection",
    "WeightsFn",
    "acquisition_factory",
    "evaluate_on",
    "incumbent",
    "make_acquisition",
    "select_query",
    "weights_kl",
]

"""Query selection over the library of observed outcomes (Daniel et al. 2014, Table I)."""

from rewardgp.acquisition.epd import ExpectedPolicyDivergence, weights_kl
from rewardgp.acquisition.functions import (
    ACQUISITIONS,
    AcquisitionFactory,
    acquisition_factory,
    evaluate_on,
    incumbent,
)
from rewardgp.acquisition.hedge import GPHedge
from rewardgp.acquisition.library import OutcomeLibrary
from rewardgp.acquisition.selection import Query, Selection, select_query

__all__ = [
    "ACQUISITIONS",
    "AcquisitionFactory",
    "ExpectedPolicyDivergence",
    "GPHedge",
    "OutcomeLibrary",
    "Query",
    "Selection",
    "acquisition_factory",
    "evaluate_on",
    "incumbent",
    "select_query",
    "weights_kl",
]

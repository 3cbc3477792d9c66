"""The built-in raters' construction from an experiment's configuration."""

import pytest

from rewardgp.experiments.active import ActiveExperiment
from rewardgp.experiments.registry import make_rater
from rewardgp.tasks.via_point import ViaPointTask


def test_the_programmed_expert_takes_its_tie_band_from_rater_options():
    task = ViaPointTask()
    expert = make_rater(ActiveExperiment(rater_options={"tie_band": 0.5}), task)
    assert expert.tie_band == 0.5
    assert make_rater(ActiveExperiment(), task).tie_band == 0.0


def test_an_unknown_option_of_the_programmed_expert_is_refused_naming_it():
    with pytest.raises(ValueError, match=r"\['seed'\] are not options of the programmed expert"):
        make_rater(ActiveExperiment(rater_options={"seed": 3}), ViaPointTask())

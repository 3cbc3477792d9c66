import dataclasses
import math

import pytest

from rewardgp.logging import check_plain
from rewardgp.raters import Query, Rating


def test_question_progress():
    q = Query(query_id=4, rollout_id=9, iteration=1, kind="query", number=3, expected=20, at_most=202)
    assert q.progress() == "question 3 of about 20 (at most 202)"
    assert Query(1, 2, 0, "initial", 1).progress() == "question 1"


def rating(**changes):
    base = Rating(
        query_id=3,
        rollout_id=7,
        iteration=1,
        kind="query",
        value=6.5,
        rater="web",
        time=1.7e9,
        outcome=(0.25, -1.0),
        acquisition_value=0.5,
        ratio=2.0,
    )
    return dataclasses.replace(base, **changes)


def test_a_rating_is_plain_in_a_checkpoint_and_comes_back_equal():
    for r in (rating(), rating(query_id=None, time=math.nan, value=math.nan)):
        state = r.state_dict()
        check_plain(state, what="a rating")  # what atomic_save accepts
        assert state["outcome"] == [0.25, -1.0] and type(state["outcome"]) is list
        again = Rating.from_state_dict(state)
        assert repr(again) == repr(r) and type(again.outcome) is tuple


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"query_id": None}, "query_id"),  # no store numbered it: not an answer to store
        ({"rollout_id": -1}, "rollout_id"),
        ({"iteration": True}, "iteration"),
        ({"kind": "other"}, "kind"),
        ({"value": math.inf}, "value"),
        ({"rater": ""}, "rater"),
        ({"time": math.nan}, "time"),
        ({"outcome": ()}, "outcome"),
        ({"outcome": [1.0]}, "outcome"),
        ({"acquisition_value": "high"}, "acquisition_value"),
        ({"ratio": None}, "ratio"),
        ({"acquisition_value": -math.inf}, "acquisition_value"),
    ],
)
def test_validate_names_the_first_bad_field(changes, field):
    rating().validate()
    rating(value=math.nan, acquisition_value=math.nan, ratio=math.nan).validate()  # skipped, not nominated
    with pytest.raises(ValueError, match=f"field '{field}': must be"):
        rating(**changes).validate()

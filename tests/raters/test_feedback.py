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


def comparison(**changes):
    from rewardgp.raters import Comparison

    base = Comparison(
        query_id=5,
        first_id=7,
        second_id=9,
        iteration=2,
        kind="query",
        answer=1.0,
        rater="web",
        time=1.7e9,
        first_outcome=(0.25, -1.0),
        second_outcome=(0.5, 0.0),
        acquisition_value=0.5,
        ratio=2.0,
    )
    return dataclasses.replace(base, **changes)


def test_a_question_is_a_comparison_when_it_names_a_second_rollout():
    from rewardgp.raters import ABOUT_EQUAL, FIRST_BETTER, SECOND_BETTER

    assert (FIRST_BETTER, SECOND_BETTER, ABOUT_EQUAL) == (1.0, -1.0, 0.0)
    assert not Query(1, 2, 0, "query", 1).is_comparison
    assert Query(1, 2, 0, "query", 1, second_rollout_id=3).is_comparison


def test_a_comparison_is_plain_in_a_checkpoint_and_comes_back_equal():
    from rewardgp.raters import Comparison

    for c in (comparison(), comparison(query_id=None, time=math.nan, answer=math.nan), comparison(answer=0.0)):
        state = c.state_dict()
        check_plain(state, what="a comparison")
        assert state["second_outcome"] == [0.5, 0.0] and type(state["first_outcome"]) is list
        again = Comparison.from_state_dict(state)
        assert repr(again) == repr(c) and type(again.second_outcome) is tuple
    comparison().validate()
    comparison(answer=-1, query_id=0).validate()  # an int code is a code
    assert comparison(answer=math.nan).skipped and not comparison().skipped


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"first_id": -1}, "field 'first_id'"),
        ({"second_id": 7}, "field 'second_id': must differ"),
        ({"second_id": True}, "field 'second_id'"),
        ({"iteration": 1.0}, "field 'iteration'"),
        ({"kind": "guess"}, "field 'kind'"),
        ({"answer": 0.5}, "field 'answer'"),
        ({"answer": 2.0}, "field 'answer'"),
        ({"answer": math.inf}, "field 'answer'"),
        ({"answer": True}, "field 'answer'"),
        ({"answer": "1"}, "field 'answer'"),
        ({"rater": ""}, "field 'rater'"),
        ({"time": math.nan}, "field 'time'"),
        ({"first_outcome": ()}, "field 'first_outcome'"),
        ({"second_outcome": (0.5, math.nan)}, "field 'second_outcome'"),
        ({"second_outcome": (0.5,)}, "field 'second_outcome': must have as many"),
        ({"ratio": math.inf}, "field 'ratio'"),
    ],
)
def test_a_bad_comparison_is_refused_naming_the_field(changes, match):
    with pytest.raises(ValueError, match=match):
        comparison(**changes).validate()

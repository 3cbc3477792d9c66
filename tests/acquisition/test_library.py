import math

import pytest
import torch

from rewardgp.acquisition import OutcomeLibrary

D64 = torch.float64


def test_add_rate_and_read_back():
    library = OutcomeLibrary(3)
    first = library.add(torch.zeros(4, 3, dtype=D64), iteration=0)
    second = library.add(torch.ones(2, 3, dtype=D64), iteration=1)
    assert first.tolist() == [0, 1, 2, 3] and second.tolist() == [4, 5]
    assert library.rollout_ids.tolist() == [0, 1, 2, 3, 4, 5]
    assert library.iterations.tolist() == [0, 0, 0, 0, 1, 1]
    library.rate(4, 2.5)
    assert library.num_rated == 1 and library.rated.tolist() == [False] * 4 + [True, False]
    x, r = library.rated_data()
    assert torch.equal(x, torch.ones(1, 3, dtype=D64)) and r.tolist() == [2.5]
    assert library.index_of(4) == 4


def test_a_rating_is_never_replaced_or_lost():
    library = OutcomeLibrary(2)
    library.add(torch.zeros(3, 2, dtype=D64), iteration=0)
    library.rate(1, 7.0)
    with pytest.raises(ValueError, match="already rated \\(7.0\\); a rating is never replaced"):
        library.rate(1, 3.0)
    assert library.ratings[1].item() == 7.0
    restored = OutcomeLibrary.from_state_dict(library.state_dict())
    assert torch.equal(restored.outcomes, library.outcomes)
    assert restored.ratings[1].item() == 7.0 and restored.num_rated == 1
    assert torch.equal(restored.rollout_ids, library.rollout_ids)


@pytest.mark.parametrize(
    ("outcomes", "message"),
    [
        (torch.zeros(2, 4, dtype=D64), "must have 3 columns"),
        (torch.zeros(2, 3, dtype=torch.float32), "must have dtype torch.float64"),
        (torch.zeros(0, 3, dtype=D64), "must not be empty"),
        (torch.tensor([[0.0, math.nan, 0.0]], dtype=D64), "outcomes must be finite; got nan at index \\(0, 1\\)"),
        (torch.zeros(3, dtype=D64), "must have 2 dimensions"),
    ],
)
def test_bad_outcomes_are_refused_and_change_nothing(outcomes, message):
    library = OutcomeLibrary(3)
    library.add(torch.zeros(1, 3, dtype=D64), iteration=0)
    with pytest.raises(ValueError, match=message):
        library.add(outcomes, iteration=1)
    assert len(library) == 1


def test_bad_ratings_and_ids_are_refused():
    library = OutcomeLibrary(1)
    library.add(torch.zeros(2, 1, dtype=D64), iteration=0, rollout_ids=torch.tensor([10, 11]))
    with pytest.raises(ValueError, match="rating must be finite; got nan for index 0"):
        library.rate(0, math.nan)
    with pytest.raises(ValueError, match="index must be in \\[0, 2\\)"):
        library.rate(5, 1.0)
    with pytest.raises(ValueError, match="rollout_ids must be new and distinct"):
        library.add(torch.zeros(1, 1, dtype=D64), iteration=1, rollout_ids=torch.tensor([11]))
    with pytest.raises(ValueError, match="iteration must be >= 0"):
        library.add(torch.zeros(1, 1, dtype=D64), iteration=-1)
    with pytest.raises(ValueError, match="rollout_id 99 is not in the library"):
        library.index_of(99)
    assert library.num_rated == 0 and len(library) == 2

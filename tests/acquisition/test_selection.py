import pytest
import torch
from botorch.acquisition import AcquisitionFunction

from rewardgp.acquisition import OutcomeLibrary, acquisition_factory, incumbent, select_query
from rewardgp.models import RewardGP

D64 = torch.float64


class Fixed(AcquisitionFunction):
    """Acquisition values set by the test, looked up by the outcome's first coordinate."""

    def __init__(self, model, values: dict[float, float]):
        super().__init__(model)
        self.values = values

    def forward(self, X):
        return torch.tensor([self.values[round(float(x), 6)] for x in X[..., 0, 0]], dtype=X.dtype)


def make(generator, n=20, rated=6):
    x = torch.rand(n, 2, generator=generator, dtype=D64)
    x[:, 0] = torch.arange(n, dtype=D64) / n  # distinct first coordinates for Fixed
    library = OutcomeLibrary(2)
    library.add(x, iteration=0)
    for i in range(rated):
        library.rate(i, float(torch.sin(4 * x[i]).sum()))
    model = RewardGP(*library.rated_data()).fit()
    return library, model


def test_never_returns_a_rated_outcome(generator):
    for trial in range(20):
        g = torch.Generator().manual_seed(trial)
        library, model = make(g, n=15, rated=int(torch.randint(1, 14, (1,), generator=g)))
        for name in ("pi", "ei", "ucb"):
            acq = acquisition_factory(name)(model, incumbent(model, library.rated_data()[0]))
            for top_k in (1, 3, 15):
                selection = select_query(model, library, acq, threshold=0.0, top_k=top_k)
                if selection.query is not None:
                    assert not bool(library.rated[selection.query.index])


def test_the_lambda_rule(generator):
    library, model = make(generator)
    # Make outcome 10 the argmax.
    values = {round(float(x), 6): 0.0 for x in library.outcomes[:, 0]}
    values[round(float(library.outcomes[10, 0]), 6)] = 1.0
    acq = Fixed(model, values)
    _, std = model.predict(library.outcomes[10:11])
    ratio = float(std) / float(model.noise_std)
    asked = select_query(model, library, acq, threshold=ratio * 0.99)
    assert asked.query is not None and asked.query.index == 10 and asked.reason == "query"
    assert asked.query.ratio == pytest.approx(ratio)
    assert asked.query.rollout_id == 10 and asked.query.iteration == 0
    silent = select_query(model, library, acq, threshold=ratio * 1.01)
    assert silent.query is None and silent.reason == "certain" and silent.nominee == 10


def test_a_rated_argmax_stops_asking_unless_top_k(generator):
    library, model = make(generator)
    values = {round(float(x), 6): 0.0 for x in library.outcomes[:, 0]}
    values[round(float(library.outcomes[2, 0]), 6)] = 2.0  # rated
    values[round(float(library.outcomes[12, 0]), 6)] = 1.0  # unrated, second best
    acq = Fixed(model, values)
    stop = select_query(model, library, acq, threshold=0.0)
    assert stop.query is None and stop.reason == "rated" and stop.nominee == 2
    go = select_query(model, library, acq, threshold=0.0, top_k=2)
    assert go.query is not None and go.query.index == 12 and go.nominee == 2


def test_candidates_restrict_the_choice(generator):
    library, model = make(generator)
    acq = acquisition_factory("ucb")(model, incumbent(model, library.rated_data()[0]))
    mask = torch.zeros(len(library), dtype=torch.bool)
    mask[15:] = True
    selection = select_query(model, library, acq, threshold=0.0, candidates=mask)
    assert selection.query is not None and selection.query.index >= 15
    same = select_query(model, library, acq, threshold=0.0, candidates=torch.arange(15, 20))
    assert same.query.index == selection.query.index
    empty = select_query(model, library, acq, threshold=0.0, candidates=torch.zeros(20, dtype=torch.bool))
    assert empty.query is None and empty.reason == "no candidates"


def test_bad_selection_arguments(generator):
    library, model = make(generator)
    acq = acquisition_factory("ucb")(model, torch.tensor(0.0, dtype=D64))
    with pytest.raises(ValueError, match="threshold must be >= 0"):
        select_query(model, library, acq, threshold=-1.0)
    with pytest.raises(ValueError, match="top_k must be >= 1"):
        select_query(model, library, acq, threshold=1.0, top_k=0)
    with pytest.raises(ValueError, match="candidate mask must have shape \\(20,\\)"):
        select_query(model, library, acq, threshold=1.0, candidates=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="candidate indices must be in"):
        select_query(model, library, acq, threshold=1.0, candidates=torch.tensor([25]))

import math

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


def closed_form(name, model, library):
    """log PI, log EI or UCB (beta = 2) at every library outcome, by their formulas, and the std.

    PI and EI in logs: far below the incumbent they underflow to ties at 0, which their logs,
    ordered the same way, do not.
    """
    best = model.predict(library.rated_data()[0])[0].max()
    mean, std = model.predict(library.outcomes)
    z = (mean - best) / std
    if name == "pi":
        return torch.special.log_ndtr(z), std
    if name == "ei":
        # z Phi(z) + phi(z) = phi(z) (1 + z Phi(z) / phi(z)), Phi / phi = sqrt(pi / 2) erfcx(-z / sqrt 2).
        mills = math.sqrt(math.pi / 2) * torch.special.erfcx(-z / math.sqrt(2))
        log_phi = -0.5 * z**2 - 0.5 * math.log(2 * math.pi)
        return torch.log(std) + log_phi + torch.log1p(z * mills), std
    return mean + math.sqrt(2.0) * std, std


def expected(values, std, noise, rated, *, threshold, top_k):
    """Table I by hand: the first of the top_k by value that is unrated with sigma/sigma_n > lambda."""
    order = sorted(range(len(values)), key=lambda i: -float(values[i]))
    for i in order[:top_k]:
        if not bool(rated[i]) and float(std[i]) / noise > threshold:
            return i, "query", order[0]
    return None, "rated" if bool(rated[order[0]]) else "certain", order[0]


def test_selection_is_table_one_by_hand():
    reasons = []
    for trial in range(12):
        g = torch.Generator().manual_seed(trial)
        library, model = make(g, n=15, rated=int(torch.randint(2, 14, (1,), generator=g)))
        noise = float(model.noise_std)
        for name in ("pi", "ei", "ucb"):
            values, std = closed_form(name, model, library)
            acq = acquisition_factory(name)(model, incumbent(model, library.rated_data()[0]))
            ratios = (std / noise).sort().values
            middle = float(ratios[6:8].mean())  # between two outcomes' ratios, at neither
            for top_k, threshold in ((1, 0.0), (3, 0.0), (15, 0.0), (1, middle), (3, middle)):
                index, reason, argmax = expected(values, std, noise, library.rated, threshold=threshold, top_k=top_k)
                selection = select_query(model, library, acq, threshold=threshold, top_k=top_k)
                assert (selection.reason, selection.argmax) == (reason, argmax), (trial, name, top_k, threshold)
                if index is None:
                    assert selection.nominee is None
                else:
                    assert selection.nominee.index == index and not bool(library.rated[index])
                    value = float(values[index]) if name == "ucb" else math.exp(float(values[index]))
                    assert selection.nominee.acquisition_value == pytest.approx(value, rel=1e-8)
                reasons.append(reason)
    assert {"query", "rated", "certain"} <= set(reasons)  # every branch was taken


def test_a_clearly_uncertain_candidate_is_asked_about():
    # Six ratings in one corner and an unrated outcome at the far corner, where the posterior
    # standard deviation is near the prior's.
    x = torch.tensor(
        [[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1], [0.05, 0.05], [0.2, 0.15], [0.12, 0.08], [1.0, 1.0]],
        dtype=D64,
    )
    library = OutcomeLibrary(2)
    library.add(x, iteration=0)
    for i in range(6):
        library.rate(i, float(torch.sin(4 * x[i]).sum()))
    model = RewardGP(*library.rated_data()).fit()
    values, std = closed_form("ucb", model, library)
    noise = float(model.noise_std)
    assert int(values.argmax()) == 7 and float(std[7]) / noise > 2.0  # the case is as built
    acq = acquisition_factory("ucb")(model, incumbent(model, library.rated_data()[0]))
    asked = select_query(model, library, acq, threshold=2.0)
    assert asked.reason == "query" and asked.nominee.index == 7 and asked.argmax == 7
    assert asked.nominee.std == pytest.approx(float(std[7]), rel=1e-8)
    assert asked.nominee.ratio == pytest.approx(float(std[7]) / noise, rel=1e-8)
    silent = select_query(model, library, acq, threshold=float(std[7]) / noise + 1.0)
    assert silent.nominee is None and silent.reason == "certain" and silent.argmax == 7


def test_the_lambda_rule(generator):
    library, model = make(generator)
    # Make outcome 10 the argmax.
    values = {round(float(x), 6): 0.0 for x in library.outcomes[:, 0]}
    values[round(float(library.outcomes[10, 0]), 6)] = 1.0
    acq = Fixed(model, values)
    _, std = model.predict(library.outcomes[10:11])
    ratio = float(std) / float(model.noise_std)
    asked = select_query(model, library, acq, threshold=ratio * 0.99)
    assert asked.nominee is not None and asked.nominee.index == 10 and asked.reason == "query"
    assert asked.nominee.ratio == pytest.approx(ratio)
    assert asked.nominee.rollout_id == 10 and asked.nominee.iteration == 0
    silent = select_query(model, library, acq, threshold=ratio * 1.01)
    assert silent.nominee is None and silent.reason == "certain" and silent.argmax == 10


def test_a_rated_argmax_stops_asking_unless_top_k(generator):
    library, model = make(generator)
    values = {round(float(x), 6): 0.0 for x in library.outcomes[:, 0]}
    values[round(float(library.outcomes[2, 0]), 6)] = 2.0  # rated
    values[round(float(library.outcomes[12, 0]), 6)] = 1.0  # unrated, second best
    acq = Fixed(model, values)
    stop = select_query(model, library, acq, threshold=0.0)
    assert stop.nominee is None and stop.reason == "rated" and stop.argmax == 2
    go = select_query(model, library, acq, threshold=0.0, top_k=2)
    assert go.nominee is not None and go.nominee.index == 12 and go.argmax == 2


def test_candidates_restrict_the_choice(generator):
    library, model = make(generator)
    acq = acquisition_factory("ucb")(model, incumbent(model, library.rated_data()[0]))
    mask = torch.zeros(len(library), dtype=torch.bool)
    mask[15:] = True
    selection = select_query(model, library, acq, threshold=0.0, candidates=mask)
    assert selection.nominee is not None and selection.nominee.index >= 15
    same = select_query(model, library, acq, threshold=0.0, candidates=torch.arange(15, 20))
    assert same.nominee.index == selection.nominee.index
    empty = select_query(model, library, acq, threshold=0.0, candidates=torch.zeros(20, dtype=torch.bool))
    assert empty.nominee is None and empty.reason == "no candidates"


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

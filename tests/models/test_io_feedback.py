"""Saved FeedbackGPs: ratings, bounded ratings and comparisons in a plain file, rebuilt exactly."""

import pytest
import torch
from gpytorch.kernels import MaternKernel, ScaleKernel

from rewardgp.logging import CheckpointError
from rewardgp.models.feedback_gp import BoundedRatings, Comparisons, FeedbackGP, Ratings
from rewardgp.models.io import FEEDBACK_FORMAT, load_reward_model, reward_model_state, save_reward_model, saveable

D64 = torch.float64


def reward(x):
    return torch.sin(3 * x[:, 0]) - x[:, 1] ** 2


def points(n=14, seed=0):
    return torch.rand(n, 2, generator=torch.Generator().manual_seed(seed), dtype=D64)


def feedback_of(kind, x):
    """Each kind of feedback on the points ``x``: noisy ratings, ratings clipped to [0, 1] and rounded
    to 0.25, comparisons of neighbours with two ties."""
    f = reward(x)
    g = torch.Generator().manual_seed(1)
    idx = torch.arange(x.shape[0])
    if kind == "ratings":
        return {"ratings": Ratings(idx, f + 0.05 * torch.randn(len(f), generator=g, dtype=D64))}
    if kind == "bounded":
        y = (torch.round((f + 0.5).clamp(0, 1) * 4) / 4).clamp(0, 1)
        return {"bounded": BoundedRatings(idx, y, low=0.0, high=1.0, step=0.25)}
    pairs = torch.stack([idx[:-1], idx[1:]], 1)
    pairs = torch.where((f[pairs[:, 0]] >= f[pairs[:, 1]]).unsqueeze(1), pairs, pairs.flip(1))
    ties = torch.zeros(len(pairs), dtype=torch.bool)
    ties[[2, 7]] = True
    return {"comparisons": Comparisons(pairs, ties=ties)}


def queries():
    return torch.rand(25, 2, generator=torch.Generator().manual_seed(9), dtype=D64)


@pytest.mark.parametrize("kind", ["ratings", "bounded", "comparisons"])
def test_round_trip_keeps_the_posterior(kind, tmp_path):
    x = points()
    model = FeedbackGP(x, **feedback_of(kind, x)).fit(max_iter=40)
    assert saveable(model)
    loaded = load_reward_model(save_reward_model(model, tmp_path / "model.pt"))
    assert type(loaded) is FeedbackGP
    a, b = model.posterior(queries()), loaded.posterior(queries())
    assert (a.mean - b.mean).abs().max() <= 1e-10
    assert (a.variance - b.variance).abs().max() <= 1e-10
    assert (a.mvn.covariance_matrix - b.mvn.covariance_matrix).abs().max() <= 1e-10
    for name, p in model.named_parameters():
        assert torch.equal(p, dict(loaded.named_parameters())[name])
    # the loaded model refits alike: it is built on the same feedback with the same options
    assert loaded.num_observations == model.num_observations
    assert abs(loaded.log_marginal_likelihood() - model.log_marginal_likelihood()) <= 1e-9


def test_mixed_feedback_round_trip(tmp_path):
    x = points(12)
    feedback = {**feedback_of("bounded", x), **feedback_of("comparisons", x)}
    feedback["ratings"] = Ratings(torch.tensor([0, 3]), reward(x)[[0, 3]])
    model = FeedbackGP(x, ard=True, **feedback).fit(max_iter=30)
    loaded = load_reward_model(save_reward_model(model, tmp_path / "model.pt"))
    for u, v in zip(model.predict(queries()), loaded.predict(queries()), strict=True):
        assert (u - v).abs().max() <= 1e-10
    assert loaded.options["ard"] is True


def test_own_kernel_needs_the_factory(tmp_path):
    x = points(10)
    model = FeedbackGP(x, covar_module=ScaleKernel(MaternKernel(nu=1.5)), **feedback_of("ratings", x)).fit(max_iter=20)
    assert not saveable(model)
    path = save_reward_model(model, tmp_path / "model.pt")
    with pytest.raises(ValueError, match="its own kernel or input transform"):
        load_reward_model(path)

    def factory(p, **feedback):
        return FeedbackGP(p, covar_module=ScaleKernel(MaternKernel(nu=1.5)), **feedback)

    loaded = load_reward_model(path, factory=factory)
    assert torch.equal(model.predict(queries())[0], loaded.predict(queries())[0])


def broken(state, **changes):
    out = {**state}
    for key, value in changes.items():
        if "." in key:
            outer, inner = key.split(".")
            out[outer] = {**out[outer], inner: value}
        else:
            out[key] = value
    return out


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"options": {"covar_module": None}}, "its options must be"),
        ({"posterior.P": torch.zeros(3, 3, dtype=D64)}, "posterior's P must be"),
        ({"posterior.a": torch.full((10,), float("nan"), dtype=D64)}, "posterior's a must be"),
        ({"feedback.ratings": {"indices": torch.tensor([0, 99]), "values": torch.zeros(2, dtype=D64)}}, "must index"),
        ({"points": [[0.0, 1.0]]}, "points must be"),
        ({"state_dict": {}}, "does not fit"),
        ({"format": "rewardgp.feedback_model/9"}, "not a saved reward model"),
    ],
)
def test_a_wrong_file_is_refused_clearly(change, message, tmp_path):
    x = points(10)
    state = reward_model_state(FeedbackGP(x, **feedback_of("ratings", x)))
    assert state["format"] == FEEDBACK_FORMAT
    torch.save(broken(state, **change), tmp_path / "model.pt")
    with pytest.raises(ValueError, match=message):
        load_reward_model(tmp_path / "model.pt")


def test_a_corrupt_file_is_a_checkpoint_error(tmp_path):
    x = points(10)
    path = save_reward_model(FeedbackGP(x, **feedback_of("comparisons", x)), tmp_path / "model.pt")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        load_reward_model(path)

"""Distance-aware deep kernels over raw recordings (``distance=``): a kernel on the recording
itself beside the learned features, so that the variance grows away from the ratings even where
the extractor collapses (van Amersfoort et al. 2021)."""

import itertools
import math

import pytest
import torch
from gpytorch.mlls import ExactMarginalLogLikelihood

from rewardgp.models import SequenceDeepKernelRewardGP, build_model
from rewardgp.models.gp import RewardGP
from rewardgp.models.io import load_reward_model, save_reward_model

D64 = torch.float64
L, K = 9, 2


def traces(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth 2-channel recordings of 2 latent numbers, far from unit scale, and a reward of them."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, L, dtype=D64)
    a, b = (torch.rand(n, 1, generator=g, dtype=D64) for _ in range(2))
    x = torch.stack([10 + 5 * a * torch.sin(2 * math.pi * t), -3 + 0.1 * b * t], dim=-1).reshape(n, -1)
    return x, -((a.squeeze(-1) - 0.6) ** 2) - (b.squeeze(-1) - 0.3) ** 2


def model_of(distance: str, x, y, **kw) -> SequenceDeepKernelRewardGP:
    return SequenceDeepKernelRewardGP(
        x, y, samples=L, architecture="mlp", feature_dim=2, hidden=4, distance=distance, **kw
    )


def collapse(model: SequenceDeepKernelRewardGP) -> None:
    """Every recording to the same features: the extractor's last layer zero."""
    with torch.no_grad():
        last = model.feature_extractor.body[-1]
        last.weight.zero_()
        last.bias.zero_()


def latent_variance(model, x) -> tuple[torch.Tensor, torch.Tensor]:
    """The posterior and the prior variance of the latent reward at ``x`` (standardised units)."""
    model.eval()
    with torch.no_grad():
        posterior = model(x).variance
        _, prior = model.kernel_matrix(x)
    return posterior, prior.to_dense().diagonal()


@pytest.mark.parametrize("distance", ["none", "product", "gp_sum"])
def test_the_variance_far_from_the_ratings_returns_to_the_prior_even_with_a_collapsed_extractor(distance):
    x, y = traces(15, 0)
    model = model_of(distance, x, y)
    if distance == "gp_sum":
        model.raw_distance.fit_scale(model.outcomes, model.ratings)
    collapse(model)
    model.likelihood.noise = 1e-3
    far = x[:3].clone()
    far[:, 0::2] += 200.0  # the first channel moved by about 40 of its standard deviations
    posterior, prior = latent_variance(model, far)
    if distance == "none":  # the collapsed deep kernel: as certain as at its ratings, the failure
        assert (posterior < 0.05 * prior).all()
    elif distance == "product":
        assert torch.allclose(posterior, prior, rtol=1e-6)
    else:  # the raw GP's share of the prior variance is back, the deep kernel's is explained away
        s = float(model.raw_distance.outputscale())
        assert s > 0.05
        assert (posterior >= s * (1 - 1e-6)).all() and (posterior <= prior).all()
    near, near_prior = latent_variance(model, x[:3])
    assert (near < 0.05 * near_prior).all()  # at the ratings themselves every kernel is certain


def test_the_raw_kernels_equal_a_plain_computation():
    x, y = traces(7, 1)
    for distance in ("product", "sum"):
        model = model_of(distance, x, y, distance_scale=0.7)
        with torch.no_grad():
            u = (
                x.reshape(7, L, K) - model.feature_extractor.standardize.mean
            ) / model.feature_extractor.standardize.std
            u = u.reshape(7, -1)
            pair_distances = sorted(float((u[i] - u[j]).norm()) for i, j in itertools.combinations(range(7), 2))
            median = pair_distances[len(pair_distances) // 2]  # 21 pairs: the middle one
            z = model.feature_extractor(x)
            ls = model.covar_module.base_kernel.lengthscale.reshape(-1)
            s = float(model.covar_module.outputscale)
            _, covar = model.kernel_matrix(x)
            for i, j in itertools.product(range(7), repeat=2):
                deep = s * math.exp(-0.5 * float((((z[i] - z[j]) / ls) ** 2).sum()))
                raw = math.exp(-0.5 * float((u[i] - u[j]).pow(2).sum()) / (0.7 * median) ** 2)
                want = deep * raw if distance == "product" else deep + float(model.raw_distance.outputscale()) * raw
                assert float(covar.to_dense()[i, j]) == pytest.approx(want, rel=1e-10, abs=1e-14)


def _mll(model) -> torch.Tensor:
    model.train()
    return ExactMarginalLogLikelihood(model.likelihood, model)(model(*model.train_inputs), model.train_targets)


@pytest.mark.parametrize("distance", ["sum", "product", "gp_sum"])
def test_gradients_flow_through_the_marginal_likelihood_to_the_extractor_and_the_raw_scale(distance):
    x, y = traces(12, 2)
    model = model_of(distance, x, y)
    if distance == "gp_sum":
        model.raw_distance.fit_scale(model.outcomes, model.ratings)
    network, rest = model._trained_parameters()
    if distance == "sum":
        assert any(p is model.raw_distance.raw_outputscale for p in rest)
    else:  # the fixed scales are not trained
        assert not list(model.raw_distance.parameters())
    params = network + [p for p in rest if p is getattr(model.raw_distance, "raw_outputscale", None)]
    grads = torch.autograd.grad(_mll(model), params)
    assert all(torch.isfinite(g).all() for g in grads)
    assert all(float(g.abs().max()) > 0 for g in grads[::2])
    h = 1e-6
    for p, g in zip(params, grads, strict=True):
        j = p.numel() // 2
        with torch.no_grad():
            p.view(-1)[j] += h
            up = float(_mll(model))
            p.view(-1)[j] -= 2 * h
            down = float(_mll(model))
            p.view(-1)[j] += h
        assert (up - down) / (2 * h) == pytest.approx(float(g.view(-1)[j]), rel=1e-5, abs=1e-8)


def test_gp_sum_without_its_deep_part_is_the_plain_raw_gp_and_it_is_saved_and_loaded(tmp_path):
    x, y = traces(14, 3)
    model = build_model("deep_sequence", x, y, samples=L, hidden=4, steps=10, distance="gp_sum").fit()
    gp = RewardGP(x, y).fit()
    assert float(model.raw_distance.lengthscale) == pytest.approx(
        float(gp.covar_module.base_kernel.lengthscale.detach())
    )
    loaded = load_reward_model(save_reward_model(model, tmp_path / "m.pt"))
    test, _ = traces(5, 4)
    assert torch.equal(loaded.predict(test)[0], model.predict(test)[0])
    assert torch.equal(loaded.predict(test)[1], model.predict(test)[1])
    # the deep kernel switched off, the GP's noise and mean: the plain GP's posterior
    model.train()  # drops the cached prediction strategy
    with torch.no_grad():
        model.covar_module.outputscale = 1e-6
        model.likelihood.noise = gp.likelihood.noise
        model.mean_module.constant.copy_(gp.mean_module.constant)
    mean, std = model.predict(test)
    want_mean, want_std = gp.predict(test)
    assert torch.allclose(mean, want_mean, rtol=1e-4, atol=1e-5 * float(y.std()))
    assert torch.allclose(std, want_std, rtol=1e-3)


def test_raw_noise_holds_the_noise_at_the_plain_raw_gps_fit():
    x, y = traces(12, 6)
    model = build_model("deep_sequence", x, y, samples=L, hidden=4, steps=15, distance="gp_sum", raw_noise=True)
    _, rest = model._trained_parameters()
    assert not any(p is model.likelihood.raw_noise for p in rest)
    model.fit()
    gp = RewardGP(x, y).fit()
    assert float(model.likelihood.noise.detach()) == pytest.approx(float(gp.likelihood.noise.detach()), rel=1e-9)
    assert model.spec.kwargs["raw_noise"] is True


def test_bad_distance_options_are_refused():
    x, y = traces(6, 5)
    with pytest.raises(ValueError, match="distance must be one of"):
        model_of("far", x, y)
    with pytest.raises(ValueError, match="distance_scale"):
        model_of("product", x, y, distance_scale=0.0)
    with pytest.raises(ValueError, match="raw_noise=True needs distance='gp_sum'"):
        model_of("product", x, y, raw_noise=True)


def test_a_resumed_gp_sum_run_ends_as_an_uninterrupted_one(tmp_path):
    from dataclasses import replace

    from _toy import NoisyRater, ToyTask, small_run, stop_and_resume

    from rewardgp.experiments.active import run

    base = small_run(
        iterations=3,
        seed=8,
        model="deep_sequence",
        model_options={"samples": 3, "hidden": 4, "steps": 20, "refit_steps": 5, "distance": "gp_sum"},
    )
    task = ToyTask()
    straight = run(replace(base, run_dir=str(tmp_path / "straight")), task=task, rater=NoisyRater(task))
    assert straight.learner.model.raw_distance is not None

    again = stop_and_resume(base, tmp_path / "stopped", at=1)
    assert again.history == straight.history
    x = torch.randn(5, 3, dtype=D64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again.learner.model.predict(x)[0], straight.learner.model.predict(x)[0])

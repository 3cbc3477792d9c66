"""Deep kernels over raw recordings: gradients through the marginal likelihood, the closed-form
leave-one-out choice, the autoencoder on unrated outcomes, and a resumed run."""

import math
from dataclasses import replace

import pytest
import torch
from _toy import NoisyRater, ToyTask, small_run, stop_and_resume
from botorch.acquisition import UpperConfidenceBound
from gpytorch.mlls import ExactMarginalLogLikelihood

from rewardgp.experiments.active import run
from rewardgp.models import (
    PretrainedSequenceRewardGP,
    SequenceDeepKernelRewardGP,
    build_model,
)
from rewardgp.models.io import load_reward_model, save_reward_model
from rewardgp.models.sequence import SequenceAutoencoder

D64 = torch.float64
L, K = 9, 2  # a tiny recording: 9 samples of 2 channels


def traces(n: int, g: torch.Generator, samples: int = L) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth 2-channel recordings driven by 3 latent numbers (amplitude, phase, drift), far from
    unit scale; the reward depends on the amplitude and the drift only."""
    t = torch.linspace(0, 1, samples, dtype=D64)
    a, phase, drift = (torch.rand(n, 1, generator=g, dtype=D64) for _ in range(3))
    x = a * torch.sin(2 * math.pi * t + 3 * phase)
    y = drift * t + 0.3 * a * torch.cos(2 * math.pi * t)
    outcomes = torch.stack([10 + 5 * x, -3 + 0.01 * y], dim=-1).reshape(n, -1)
    reward = -((a.squeeze(-1) - 0.6) ** 2) - (drift.squeeze(-1) - 0.3) ** 2
    return outcomes, reward


def _mll(model) -> torch.Tensor:
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    model.train()
    return mll(model(*model.train_inputs), model.train_targets)


@pytest.mark.parametrize("architecture", ["conv", "mlp", "linear"])
def test_the_extractors_gradients_flow_through_the_marginal_likelihood(architecture):
    x, y = traces(12, torch.Generator().manual_seed(0))
    model = SequenceDeepKernelRewardGP(x, y, samples=L, architecture=architecture, feature_dim=2, hidden=3)
    loss = _mll(model)
    params = list(model.feature_extractor.parameters())
    grads = torch.autograd.grad(loss, params)
    assert all(torch.isfinite(g).all() for g in grads)
    assert all(float(g.abs().max()) > 0 for g in grads[::2])  # every weight tensor is reached
    # central differences in float64 on a few entries of every tensor
    h = 1e-6
    for p, g in zip(params, grads, strict=True):
        for j in range(min(3, p.numel())):
            with torch.no_grad():
                p.view(-1)[j] += h
                up = float(_mll(model))
                p.view(-1)[j] -= 2 * h
                down = float(_mll(model))
                p.view(-1)[j] += h
            assert (up - down) / (2 * h) == pytest.approx(float(g.view(-1)[j]), rel=1e-5, abs=1e-8)


def test_leave_one_out_density_equals_refitting_without_each_point():
    x, y = traces(10, torch.Generator().manual_seed(1))
    model = SequenceDeepKernelRewardGP(x, y, samples=L, architecture="mlp", feature_dim=2, hidden=4).fit(steps=20)
    model.train()
    with torch.no_grad():
        fast = float(model.loo_log_predictive())
        z = model.feature_extractor(model.train_inputs[0])
        t = model.train_targets - model.mean_module(z)
        Kf = model.covar_module(z).to_dense()
        noise = float(model.likelihood.noise)
        plain = []
        for i in range(len(t)):
            keep = [j for j in range(len(t)) if j != i]
            A = Kf[keep][:, keep] + noise * torch.eye(len(keep), dtype=D64)
            k = Kf[i, keep]
            mu = k @ torch.linalg.solve(A, t[keep])
            var = Kf[i, i] + noise - k @ torch.linalg.solve(A, k)
            plain.append(-0.5 * math.log(2 * math.pi * float(var)) - 0.5 * float(t[i] - mu) ** 2 / float(var))
    model.eval()
    assert fast == pytest.approx(sum(plain) / len(plain), rel=1e-9, abs=1e-9)


def test_the_fit_keeps_the_checkpoint_of_best_leave_one_out_density():
    x, y = traces(15, torch.Generator().manual_seed(2))
    model = SequenceDeepKernelRewardGP(x, y, samples=L, feature_dim=2, hidden=4, steps=60, check_every=10).fit()
    curve = model.training_curve
    assert [c["step"] for c in curve] == [0, 10, 20, 30, 40, 50, 60]
    model.train()
    with torch.no_grad():
        kept = float(model.loo_log_predictive())
    model.eval()
    assert kept == pytest.approx(max(c["loo"] for c in curve), rel=1e-12)


def test_the_autoencoder_improves_on_its_own_held_out_rollouts():
    g = torch.Generator().manual_seed(3)
    x, _ = traces(200, g, samples=17)
    train, held_out = x[:120], x[120:]
    auto = SequenceAutoencoder(17, K, 3, architecture="conv", hidden=8, generator=g, dtype=D64)
    auto.encoder.standardize.set_from(train)
    with torch.no_grad():
        before = float(auto.reconstruction_loss(held_out))
        column_means = auto.encoder.standardize(train).flatten(-2).mean(0)
        trivial = float((auto.encoder.standardize(held_out).flatten(-2) - column_means).pow(2).mean())
    curve = auto.train_on(train, steps=200, lr=1e-2)
    with torch.no_grad():
        after = float(auto.reconstruction_loss(held_out))
    assert curve[-1] < curve[0]
    assert after < 0.5 * before and after < 0.3 * trivial, (before, trivial, after)


def test_pretraining_is_on_the_outcomes_handed_over_and_refreshed_as_they_grow():
    g = torch.Generator().manual_seed(4)
    x, y = traces(80, g)
    model = PretrainedSequenceRewardGP(
        x[:8], y[:8], samples=L, feature_dim=2, hidden=4, steps=5, pretrain_steps=5, refresh_steps=3
    )
    model.observe_unrated(x[:20])
    model.fit()
    assert int(model.pretrained_at) == 20 and len(model.pretraining_curve) == 5
    # the extractor starts as the encoder: same features
    assert torch.equal(model.autoencoder.encoder.standardize.mean, model.feature_extractor.standardize.mean)
    model.observe_unrated(x[:29])  # grew by less than 1.5x: no refresh
    bigger = model.refit(x[:10], y[:10])
    assert int(bigger.pretrained_at) == 20
    bigger.observe_unrated(x[:30])
    again = bigger.refit(x[:12], y[:12])
    assert int(again.pretrained_at) == 30 and len(again.pretraining_curve) == 3


def test_same_seed_same_model_and_bad_options_are_refused():
    x, y = traces(20, torch.Generator().manual_seed(5))
    a = build_model("deep_sequence_pretrained", x, y, samples=L, hidden=4, steps=10, pretrain_steps=10).fit()
    b = build_model("deep_sequence_pretrained", x, y, samples=L, hidden=4, steps=10, pretrain_steps=10).fit()
    assert torch.equal(a.predict(x[:3])[0], b.predict(x[:3])[0])
    with pytest.raises(ValueError, match="no option 'hiden'"):
        build_model("deep_sequence", x, y, samples=L, hiden=4)
    with pytest.raises(ValueError, match="samples must divide"):
        build_model("deep_sequence", x, y, samples=7)
    with pytest.raises(ValueError, match="architecture"):
        build_model("deep_sequence", x, y, samples=L, architecture="rnn")


def test_botorch_acquisition_noise_and_a_saved_model(tmp_path):
    x, y = traces(20, torch.Generator().manual_seed(6))
    model = build_model("deep_sequence", x, y, samples=L, hidden=4, steps=30).fit()
    loaded = load_reward_model(save_reward_model(model, tmp_path / "m.pt"))
    assert isinstance(loaded, SequenceDeepKernelRewardGP)
    assert torch.equal(loaded.predict(x[:4])[0], model.predict(x[:4])[0])
    values = UpperConfidenceBound(model, beta=2.0)(x[:5, None, :])
    assert values.shape == (5,) and torch.isfinite(values).all()
    assert model.noise_std.dim() == 0 and float(model.noise_std) > 0
    assert model.embed(x).shape == (20, 4)


BASE = small_run(
    iterations=3,
    seed=7,
    model="deep_sequence_pretrained",
    model_options={"samples": 3, "hidden": 4, "steps": 20, "refit_steps": 5, "pretrain_steps": 20, "refresh_steps": 5},
)


def test_a_resumed_pretrained_deep_kernel_run_ends_as_an_uninterrupted_one(tmp_path):
    task = ToyTask()
    straight = run(replace(BASE, run_dir=str(tmp_path / "straight")), task=task, rater=NoisyRater(task))
    model = straight.learner.model
    assert isinstance(model, PretrainedSequenceRewardGP)
    assert int(model.pretrained_at) > 12  # refreshed on the library the learner handed over

    again = stop_and_resume(BASE, tmp_path / "stopped", at=1)
    assert again.history == straight.history
    x = torch.randn(5, 3, dtype=D64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again.learner.model.predict(x)[0], model.predict(x)[0])
    assert int(again.learner.model.pretrained_at) == int(model.pretrained_at)

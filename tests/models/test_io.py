"""Saved reward models: plain files, rebuilt exactly through the registry, never running code."""

import os
import shlex
from pathlib import Path

import pytest
import torch
from gpytorch.kernels import MaternKernel, ScaleKernel

from rewardgp.logging import CheckpointError
from rewardgp.models import DeepKernelRewardGP, ModelSpec, RewardGP, build_model
from rewardgp.models.io import FORMAT_1, load_reward_model, reward_model_state, save_reward_model

D64 = torch.float64
BUILT_INS = {"gp": {"ard": True}, "matern": {"nu": 1.5}, "deep_kernel": {"hidden": [8], "seed": 1}}


def toy_data(n=20, d=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = 4 * torch.rand(n, d, generator=g, dtype=D64) - 1
    y = torch.sin(2 * x[:, 0]) - x[:, 1] ** 2 + 0.05 * torch.randn(n, generator=g, dtype=D64)
    return x, y


def queries(d=3):
    return 4 * torch.rand(30, d, generator=torch.Generator().manual_seed(9), dtype=D64) - 1


def fitted(name, x, y):
    model = build_model(name, x, y, **BUILT_INS[name])
    return model.fit(steps=30) if name == "deep_kernel" else model.fit()


def assert_same_posterior(a, b):
    for u, v in zip(a.predict(queries()), b.predict(queries()), strict=True):
        assert torch.equal(u, v)


def own_kernel_gp(outcomes, ratings):
    return RewardGP(outcomes, ratings, covar_module=ScaleKernel(MaternKernel(nu=0.5)))


def by_import_path(outcomes, ratings, *, nu=2.5):
    return RewardGP(outcomes, ratings, covar_module=ScaleKernel(MaternKernel(nu=nu)))


PLANTED_MARKER = Path(os.environ.get("TMPDIR", "/tmp")) / f"rewardgp-planted-{os.getpid()}"


def planted_factory(outcomes, ratings):
    PLANTED_MARKER.touch()
    return RewardGP(outcomes, ratings)


@pytest.mark.parametrize("name", list(BUILT_INS))
def test_each_built_in_is_rebuilt_exactly(name, tmp_path):
    x, y = toy_data()
    model = fitted(name, x, y)
    loaded = load_reward_model(save_reward_model(model, tmp_path / "model.pt"))
    assert type(loaded) is type(model) and loaded.spec == model.spec == ModelSpec(name, BUILT_INS[name])
    assert_same_posterior(model, loaded)
    assert torch.equal(loaded.outcomes, x) and torch.equal(loaded.ratings, y)
    for (ka, va), (kb, vb) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)


@pytest.mark.parametrize("name", ["matern", "deep_kernel"])
def test_a_loaded_model_refits_like_the_saved_one(name, tmp_path):
    x, y = toy_data(n=25)
    model = fitted(name, x[:20], y[:20])
    loaded = load_reward_model(save_reward_model(model, tmp_path / "model.pt"))
    a, b = model.refit(x, y), loaded.refit(x, y)
    assert a.spec == b.spec == model.spec
    assert_same_posterior(a, b)
    assert not torch.equal(a.predict(queries())[0], model.predict(queries())[0])  # the refit did something


def test_a_file_holds_only_tensors_and_plain_values():
    x, y = toy_data()
    state = reward_model_state(build_model("deep_kernel", x, y, hidden=(4,)))
    assert state["model"] == {"name": "deep_kernel", "kwargs": {"hidden": [4]}}
    assert state["class"] == "DeepKernelRewardGP" and "config" not in state


def test_a_model_given_its_own_kernel_loads_with_its_factory(tmp_path):
    x, y = toy_data(n=25)
    model = own_kernel_gp(x[:20], y[:20]).fit()
    assert model.spec is None
    path = save_reward_model(model, tmp_path / "model.pt")
    with pytest.raises(ValueError, match=r"model.pt: the saved RewardGP was built with its own modules .* factory="):
        load_reward_model(path)
    loaded = load_reward_model(path, factory=own_kernel_gp)
    assert_same_posterior(model, loaded)
    assert_same_posterior(model.refit(x, y), loaded.refit(x, y))


def test_an_unregistered_name_loads_only_with_a_factory(tmp_path):
    x, y = toy_data()
    model = build_model(f"{__name__}:by_import_path", x, y, nu=1.5).fit()  # a configuration may name a path
    path = save_reward_model(model, tmp_path / "model.pt")
    with pytest.raises(ValueError, match=r"names the import path 'test_io:by_import_path', which a file is never"):
        load_reward_model(path)
    loaded = load_reward_model(path, factory=by_import_path)
    assert loaded.spec == model.spec and loaded.covar_module.base_kernel.nu == 1.5
    assert_same_posterior(model, loaded)


def test_a_file_naming_an_import_path_never_runs_it(tmp_path):
    x, y = toy_data()
    state = reward_model_state(RewardGP(x, y))
    state["model"] = {"name": f"{__name__}:planted_factory", "kwargs": {}}
    torch.save(state, tmp_path / "model.pt")
    PLANTED_MARKER.unlink(missing_ok=True)
    with pytest.raises(ValueError, match="names the import path"):
        load_reward_model(tmp_path / "model.pt")
    assert not PLANTED_MARKER.exists()
    state["model"]["name"] = "planted"
    torch.save(state, tmp_path / "model.pt")
    with pytest.raises(
        ValueError, match=r"'planted', which is not a registered reward model .*MODELS\.register\('planted'\)"
    ):
        load_reward_model(tmp_path / "model.pt")


class Planted:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def test_a_planted_pickle_is_refused_and_never_runs(tmp_path):
    x, y = toy_data()
    state = reward_model_state(RewardGP(x, y))
    state["model"]["kwargs"] = {"ard": Planted(tmp_path / "marker")}
    torch.save(state, tmp_path / "model.pt")
    with pytest.raises(CheckpointError, match=r"model.pt is not a saved reward model: loading it would run code"):
        load_reward_model(tmp_path / "model.pt")
    assert not (tmp_path / "marker").exists()


def format_1_state(model, config):
    """What the format-1 writer saved: the constructor's configuration, modules and all."""
    return {
        "format": FORMAT_1,
        "class": type(model).__name__,
        "config": config,
        "outcomes": model.outcomes,
        "ratings": model.ratings,
        "state_dict": model.state_dict(),
    }


def test_a_format_1_file_of_the_default_gp_still_loads(tmp_path):
    x, y = toy_data()
    model = RewardGP(x, y, ard=True, priors=False).fit()
    config = {"covar_module": None, "ard": True, "priors": False, "noise_lower": 1e-6, "normalize_inputs": True}
    torch.save(format_1_state(model, config), tmp_path / "old.pt")
    loaded = load_reward_model(tmp_path / "old.pt")
    assert loaded.spec == ModelSpec("gp", {k: v for k, v in config.items() if k != "covar_module"})
    assert_same_posterior(model, loaded)


def test_a_format_1_file_with_modules_is_refused_saying_why(tmp_path):
    x, y = toy_data()
    model = DeepKernelRewardGP(x, y)
    config = {**model._config, "hidden": (32,)}
    torch.save(format_1_state(model, config), tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match=r"old.pt is not loaded: it was written by an older rewardgp"):
        load_reward_model(tmp_path / "old.pt")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.update(format="something/3"), "not a saved reward model: expected format"),
        (lambda s: s["model"].update(kwargs={"lengthscale": 1.0}), r"reward model 'gp' does not take"),
        (
            lambda s: s.update({"class": "DeepKernelRewardGP"}),
            "the saved model is a DeepKernelRewardGP; its factory built",
        ),
        (lambda s: s["state_dict"].pop("likelihood.noise_covar.raw_noise"), "the saved state does not fit"),
        (lambda s: s.pop("ratings"), r"it lacks \['ratings'\]"),
    ],
)
def test_inconsistent_files_are_refused(tmp_path, edit, message):
    x, y = toy_data()
    state = reward_model_state(RewardGP(x, y))
    edit(state)
    torch.save(state, tmp_path / "model.pt")
    with pytest.raises(ValueError, match=message):
        load_reward_model(tmp_path / "model.pt")


def test_files_that_are_not_models_are_refused(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_reward_model(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00\x01 not a model")
    with pytest.raises(CheckpointError, match="junk.pt is not a saved reward model: not a torch file"):
        load_reward_model(tmp_path / "junk.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty.pt is not a saved reward model: the file is empty"):
        load_reward_model(tmp_path / "empty.pt")

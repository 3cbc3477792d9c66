import pytest
import torch

from rewardgp.models import DeepKernelRewardGP, RewardGP

D64 = torch.float64


def trajectory_data(n: int, g: torch.Generator):
    """Raw 40-d outcomes (the 20 steps of a 2-d path, offset and scaled far from the unit
    cube) whose reward depends only on where the path ends: a 2-d projection of 40 inputs."""
    steps = torch.randn(n, 20, 2, generator=g, dtype=D64) * 0.3
    end = steps.sum(1)
    reward = -((end - torch.tensor([1.0, -0.5], dtype=D64)) ** 2).sum(-1)
    return 100.0 + 50.0 * steps.reshape(n, -1), reward


def test_input_transform_is_applied_in_training_as_in_prediction(generator):
    x, y = trajectory_data(30, generator)
    model = DeepKernelRewardGP(x, y, generator=generator)
    seen = []
    model.feature_extractor.register_forward_hook(lambda module, args, out: seen.append(args[0].detach()))
    model.train()
    model(model.train_inputs[0])  # what the marginal likelihood sees in training
    model.eval()
    model.posterior(x)  # prediction at the same outcomes
    # In eval mode the exact GP passes training and test inputs through together.
    train_seen, eval_seen = seen[0], seen[-1]
    assert torch.allclose(train_seen, eval_seen[:30], atol=1e-12)
    assert torch.allclose(train_seen, eval_seen[30:], atol=1e-12)
    assert float(train_seen.max()) <= 1.0 + 1e-12 and float(train_seen.min()) >= -1e-12  # normalised


@pytest.mark.parametrize("seed", [0, 1])
def test_deep_kernel_learns_raw_high_dimensional_outcomes(seed):
    generator = torch.Generator().manual_seed(seed)
    x, y = trajectory_data(350, generator)
    train, test = slice(0, 250), slice(250, 350)
    deep = DeepKernelRewardGP(x[train], y[train], generator=generator).fit()
    mean, _ = deep.predict(x[test])
    r2 = 1 - float(((mean - y[test]) ** 2).mean() / y[test].var())
    plain = RewardGP(x[train], y[train]).fit()
    plain_mean, _ = plain.predict(x[test])
    plain_r2 = 1 - float(((plain_mean - y[test]) ** 2).mean() / y[test].var())
    assert r2 > 0.9, (r2, plain_r2)
    assert r2 > plain_r2 + 0.3, (r2, plain_r2)


def test_same_seed_same_deep_model():
    x, y = trajectory_data(30, torch.Generator().manual_seed(1))
    a = DeepKernelRewardGP(x, y, generator=torch.Generator().manual_seed(5)).fit(steps=50).predict(x[:4])
    b = DeepKernelRewardGP(x, y, generator=torch.Generator().manual_seed(5)).fit(steps=50).predict(x[:4])
    assert torch.equal(a[0], b[0])


def test_refit_keeps_the_network(generator):
    x, y = trajectory_data(40, generator)
    model = DeepKernelRewardGP(x[:30], y[:30], generator=generator).fit(steps=50)
    bigger = model.add_ratings(x[30:], y[30:], refit=True)
    assert isinstance(bigger, DeepKernelRewardGP)
    assert bigger.outcomes.shape == (40, 40)
    assert bigger.feature_extractor is not model.feature_extractor


def test_the_fit_budget_is_a_model_option_kept_by_name_and_refit(generator):
    """``steps`` (``model_options.steps=`` on the command line) is the budget of every fit: a model
    with no steps is its initial state, and the budget survives ``new_like`` and the spec."""
    from rewardgp.models import build_model

    x, y = trajectory_data(20, generator)
    model = build_model("deep_kernel", x, y, hidden=[4], steps=0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    model.fit()
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # zero steps: untouched
    assert model.spec.kwargs["steps"] == 0 and model.new_like(x, y).fit_steps == 0
    trained = build_model("deep_kernel", x, y, hidden=[4], steps=3).fit()
    assert any(not torch.equal(before[k], v) for k, v in trained.state_dict().items())
    with pytest.raises(ValueError, match="steps must be an integer >= 0; got -1"):
        build_model("deep_kernel", x, y, steps=-1)

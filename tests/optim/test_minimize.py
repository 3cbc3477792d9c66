import math

import pytest
import torch

from rewardgp.optim import Interval, Positive, Unconstrained, minimize, newton


def rosenbrock(x: torch.Tensor) -> torch.Tensor:
    return (100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2).sum()


@pytest.mark.parametrize("dim", [2, 10])
def test_rosenbrock_to_1e_6(dim):
    init = {"x": torch.full((dim,), -1.2, dtype=torch.float64)}
    init["x"][1::2] = 1.0
    result = minimize(lambda p: rosenbrock(p["x"]), init, max_iter=2000, tolerance_grad=1e-12)
    assert result.converged, result.reason
    assert torch.allclose(result.params["x"], torch.ones(dim, dtype=torch.float64), atol=1e-6)
    assert result.value < 1e-12
    assert result.iterations > 10
    assert result.values[0] > result.value


def test_optimum_on_a_positivity_bound():
    # min (x + 1)^2 + (y - 2)^2 over x > 0: the optimum x = 0 sits on the bound.
    def f(p):
        return (p["x"] + 1) ** 2 + (p["y"] - 2) ** 2

    init = {"x": torch.tensor(3.0, dtype=torch.float64), "y": torch.tensor(0.0, dtype=torch.float64)}
    result = minimize(f, init, constraints={"x": Positive()}, max_iter=500)
    assert 0 < result.params["x"] < 1e-5
    assert result.params["y"].item() == pytest.approx(2.0, abs=1e-8)
    assert result.value == pytest.approx(1.0, abs=1e-5)


def test_interval_constraint_keeps_iterates_inside():
    seen = []

    def f(p):
        seen.append(p["x"].detach().clone())
        return (p["x"] - 5.0) ** 2  # unconstrained optimum outside (0, 1)

    result = minimize(f, {"x": torch.tensor(0.5, dtype=torch.float64)}, constraints={"x": Interval(0.0, 1.0)})
    assert all(0.0 < float(x) < 1.0 for x in seen)
    assert result.params["x"] > 0.999


def test_restarts_leave_a_local_minimum(generator):
    # Two basins; the start lies in the worse one (minimum near +1, value ~ +0.3).
    def f(p):
        x = p["x"]
        return ((x**2 - 1) ** 2 + 0.3 * x).sum()

    init = {"x": torch.tensor([1.0], dtype=torch.float64)}
    local = minimize(f, init)
    assert local.params["x"].item() > 0
    best = minimize(
        f,
        init,
        restarts=8,
        sample_init=lambda g: {"x": 3 * torch.randn(1, generator=g, dtype=torch.float64)},
        generator=generator,
    )
    assert best.params["x"].item() < 0
    assert best.value < local.value - 0.5
    assert len(best.restart_values) == 9
    assert best.value <= min(best.restart_values) + 1e-12


def test_same_seed_same_result():
    def f(p):
        x = p["x"]
        return (torch.sin(3 * x) + 0.1 * x**2).sum()

    init = {"x": torch.zeros(3, dtype=torch.float64)}
    a = minimize(f, init, restarts=4, generator=torch.Generator().manual_seed(3))
    b = minimize(f, init, restarts=4, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.params["x"], b.params["x"])


def test_dtype_is_kept_float32():
    result = minimize(lambda p: ((p["x"] - 2) ** 2).sum(), {"x": torch.zeros(2)}, tolerance_grad=1e-6)
    assert result.params["x"].dtype == torch.float32
    assert torch.allclose(result.params["x"], torch.full((2,), 2.0), atol=1e-4)


@pytest.mark.parametrize("constraint", [Unconstrained(), Positive(), Positive(lower=-2.0), Interval(-1.0, 3.0)])
def test_transforms_gradcheck_and_roundtrip(constraint):
    z = torch.linspace(-4, 4, 9, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(constraint.forward, (z,))
    x = constraint.forward(z).detach().requires_grad_(True)
    assert torch.autograd.gradcheck(constraint.inverse, (x,))
    assert torch.allclose(constraint.inverse(constraint.forward(z)), z, atol=1e-10)


def test_positive_inverse_is_stable_far_from_the_bound():
    x = torch.tensor([1e-8, 1.0, 50.0, 1e4], dtype=torch.float64)
    z = Positive().inverse(x)
    assert torch.isfinite(z).all()
    assert torch.allclose(Positive().forward(z), x, rtol=1e-10)


def test_bad_input_is_refused():
    f = lambda p: p["x"].sum()  # noqa: E731
    with pytest.raises(ValueError, match="x must start above its lower bound 0.0"):
        minimize(f, {"x": torch.tensor([-1.0])}, constraints={"x": Positive()})
    with pytest.raises(ValueError, match="not in init"):
        minimize(f, {"x": torch.tensor([1.0])}, constraints={"y": Positive()})
    with pytest.raises(ValueError, match="floating-point"):
        minimize(f, {"x": torch.tensor([1])})
    with pytest.raises(ValueError, match="scalar"):
        minimize(lambda p: p["x"] * 2, {"x": torch.tensor([1.0, 2.0])})
    with pytest.raises(ValueError, match="Interval needs finite lower < upper"):
        Interval(1.0, 0.0)
    with pytest.raises(ValueError, match="at least one parameter"):
        minimize(f, {})


def test_non_finite_objective_is_reported():
    result = minimize(lambda p: torch.log(p["x"]).sum() * math.inf, {"x": torch.tensor([1.0], dtype=torch.float64)})
    assert not result.converged
    assert "non-finite" in result.reason


def test_budget_reached_is_not_convergence():
    init = {"x": torch.tensor([-1.2, 1.0], dtype=torch.float64)}
    result = minimize(lambda p: rosenbrock(p["x"]), init, max_iter=3)
    assert not result.converged
    assert "budget" in result.reason


def test_works_inside_no_grad():
    with torch.no_grad():
        result = minimize(lambda p: ((p["x"] - 3) ** 2).sum(), {"x": torch.zeros(2, dtype=torch.float64)})
    assert torch.allclose(result.params["x"], torch.full((2,), 3.0, dtype=torch.float64))


def test_newton_solves_a_batch_of_quadratics_in_one_step(generator):
    a = torch.randn(4, 3, 3, generator=generator, dtype=torch.float64)
    h = a @ a.mT + torch.eye(3, dtype=torch.float64)
    target = torch.randn(4, 3, generator=generator, dtype=torch.float64)

    def derivatives(x):
        d = (x - target).unsqueeze(-1)
        return 0.5 * (d.mT @ h @ d)[:, 0, 0], (h @ d).squeeze(-1), h

    result = newton(derivatives, torch.zeros(4, 3, dtype=torch.float64))
    assert result.converged, result.reason
    assert result.iterations == 1
    assert torch.allclose(result.params["x"], target, atol=1e-12)


def logsumexp_problem(generator, b=3, n=8, d=2):
    """Convex: f(x) = log sum_i exp(a_i^T x) + |x|^2 / 2, with its closed-form derivatives."""
    a = torch.randn(b, n, d, generator=generator, dtype=torch.float64)

    def f(x):
        return torch.logsumexp((a @ x.unsqueeze(-1)).squeeze(-1), -1) + 0.5 * (x**2).sum(-1)

    def derivatives(x):
        p = torch.softmax((a @ x.unsqueeze(-1)).squeeze(-1), -1)
        mean = (p.unsqueeze(-1) * a).sum(1)
        centred = a - mean.unsqueeze(1)
        hessian = centred.mT @ (p.unsqueeze(-1) * centred) + torch.eye(d, dtype=torch.float64)
        return f(x), mean + x, hessian

    return f, derivatives


def test_newton_batch_matches_lbfgs_one_problem_at_a_time(generator):
    f, derivatives = logsumexp_problem(generator)
    x0 = torch.full((3, 2), 3.0, dtype=torch.float64)
    together = newton(derivatives, x0, tolerance_grad=1e-12)
    assert together.converged, together.reason
    for j in range(3):
        alone = minimize(lambda p, j=j: f(p["x"].expand(3, 2))[j], {"x": x0[j]}, tolerance_grad=1e-12)
        assert torch.allclose(together.params["x"][j], alone.params["x"], atol=1e-8)
    assert together.value == pytest.approx(float(f(together.params["x"]).sum()), abs=1e-12)


def test_newton_line_search_and_regularisation_tame_a_vanishing_curvature():
    # f = sqrt(1 + x^2): the full Newton step from x is -x^3 away, so pure steps diverge.
    def derivatives(x):
        s = torch.sqrt(1 + x**2)
        return s[:, 0], x / s, (s**-3).unsqueeze(-1)

    x0 = torch.tensor([[3.0], [-10.0]], dtype=torch.float64)
    for options in ({}, {"regularisation": 1.0}, {"max_step": 1.0}):
        result = newton(derivatives, x0, **options)
        assert result.converged, (options, result.reason)
        assert float(result.params["x"].abs().max()) < 1e-9


def test_newton_flat_direction_and_float32():
    # (x0 - 1)^2 with x1 free: H is singular; x1 is left where it was.
    def derivatives(x):
        g = torch.stack([2 * (x[:, 0] - 1), torch.zeros_like(x[:, 0])], -1)
        h = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype)
        h[:, 0, 0] = 2
        return (x[:, 0] - 1) ** 2, g, h

    result = newton(derivatives, torch.tensor([[5.0, 2.0]], dtype=torch.float64))
    assert result.converged and torch.allclose(result.params["x"], torch.tensor([[1.0, 2.0]], dtype=torch.float64))
    single = newton(derivatives, torch.tensor([[5.0, 2.0]]), tolerance_grad=0.0)  # stops at rounding
    assert single.converged and single.params["x"].dtype == torch.float32


def test_newton_bad_input_is_refused():
    def derivatives(x):
        return (x**2).sum(-1), 2 * x, 2 * torch.eye(x.shape[-1]).expand(x.shape[0], -1, -1)

    with pytest.raises(ValueError, match="x0 must be a floating-point b x d tensor"):
        newton(derivatives, torch.zeros(3))
    with pytest.raises(ValueError, match="max_step must be > 0"):
        newton(derivatives, torch.zeros(1, 2), max_step=0.0)
    with pytest.raises(ValueError, match="regularisation must be >= 0"):
        newton(derivatives, torch.zeros(1, 2), regularisation=-1.0)
    result = newton(lambda x: (x.sum(-1) * math.inf, x, derivatives(x)[2]), torch.ones(1, 2))
    assert not result.converged and "non-finite" in result.reason


def test_newton_final_step_is_one_quadratic_step_further(generator):
    _, derivatives = logsumexp_problem(generator)
    x0 = torch.full((3, 2), 3.0, dtype=torch.float64)
    loose = newton(derivatives, x0, tolerance_grad=1e-4)
    polished = newton(derivatives, x0, tolerance_grad=1e-4, final_step=True)
    assert polished.evaluations == loose.evaluations and "unevaluated" in polished.reason
    g_loose = derivatives(loose.params["x"])[1].abs().max()
    g_polished = derivatives(polished.params["x"])[1].abs().max()
    assert g_polished < 10 * g_loose**2 and g_polished < 1e-7

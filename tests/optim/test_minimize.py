import math

import pytest
import torch

from rewardgp.optim import Interval, Positive, Unconstrained, minimize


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

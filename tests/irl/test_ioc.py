"""Continuous IOC (Levine and Koltun 2012): the structured Laplace terms against dense autograd,
their parameter gradients, the scale, the dummy-feature schedule, and errors at the boundary."""

import itertools
import math

import pytest
import torch

from rewardgp.irl.ioc import (
    GPReward,
    Likelihood,
    LinearReward,
    StageReward,
    Trajectories,
    action_gradient,
    dense_action_hessian,
    find_feasible_dummy,
    fit,
    input_derivatives,
    laplace_terms,
    linearize,
    stage_derivatives,
)
from rewardgp.tasks.arm_ioc import ArmIOC
from rewardgp.tasks.driving import Driving
from rewardgp.tasks.plane import Plane

TOL = 1e-6


def random_trajectories(task, n, generator, scale=1.0):
    starts = task.sample_starts(n, generator=generator)
    controls = task.sample_controls(n, generator=generator) * scale
    return Trajectories(starts, controls)


def plane_reward(task, w, c):
    """A linear stage reward on the plane: grid bumps weighted by ``w``, ``c`` times -||u||^2."""
    return StageReward(lambda z: task.state_features(z) @ w, lambda u: c * task.control_features(u).squeeze(-1))


def dense_terms(total_reward, u, dummy=0.0):
    """h, log|-H| and g^T H^-1 g from the full Hessian of the summed reward by torch.func."""
    n = u.numel()
    g = torch.func.grad(total_reward)(u).reshape(n)
    H = torch.func.hessian(total_reward)(u).reshape(n, n) - dummy * torch.eye(n, dtype=u.dtype)
    h = torch.linalg.solve(H, g)
    sign, log_det = torch.linalg.slogdet(-H)
    return h, log_det, g @ h, sign, torch.linalg.eigvalsh(-H).min()


def assert_close(a, b, tol=TOL):
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    scale = max(1.0, float(b.detach().abs().max()))
    assert float((a - b).abs().max()) <= tol * scale, f"{a} != {b}"


def test_structured_terms_match_dense_autograd_on_the_plane(generator):
    task = Plane(horizon=12)
    trajectories = random_trajectories(task, 4, generator)
    w = torch.randn(25, generator=generator, dtype=torch.float64) * 0.3
    reward = plane_reward(task, w, 5.0)
    lin = linearize(task, trajectories)
    inputs = input_derivatives(task, task.rollout(trajectories.starts, trajectories.controls))
    stage = stage_derivatives(reward, inputs, trajectories.controls, create_graph=False)
    for dummy in (0.0, 3.0):
        terms = laplace_terms(stage, lin, dummy=dummy, solve=True)
        for i in range(len(trajectories)):

            def total(u, i=i):
                states = task.rollout(trajectories.starts[i : i + 1], u.unsqueeze(0))
                return (reward.state(task.reward_inputs(states)) + reward.control(u.unsqueeze(0))).sum()

            h, log_det, quad, _, min_eig = dense_terms(total, trajectories.controls[i], dummy)
            assert bool(terms.feasible[i]) == bool(min_eig > 0)
            if min_eig > 0:
                assert_close(terms.h[i].reshape(-1), h)
                assert_close(terms.log_det[i], log_det)
                assert_close(terms.quadratic[i], quad)
                T, d_u = trajectories.controls.shape[1:]
                expected = 0.5 * quad + 0.5 * log_det - 0.5 * T * d_u * math.log(2 * math.pi)
                assert_close(terms.log_likelihood[i], expected)
            else:
                assert terms.log_likelihood[i] == -math.inf
        assert terms.feasible.any(), "the test needs positive definite cases"
    # g by the backward sweep is the gradient of the return.
    g = action_gradient(stage, lin)
    for i in range(len(trajectories)):

        def total(u, i=i):
            states = task.rollout(trajectories.starts[i : i + 1], u.unsqueeze(0))
            return (reward.state(task.reward_inputs(states)) + reward.control(u.unsqueeze(0))).sum()

        assert_close(g[i], torch.func.grad(total)(trajectories.controls[i]))


def test_indefinite_hessian_is_reported_infeasible(generator):
    # A strong positive bump under weak control cost: the summed reward is convex somewhere.
    task = Plane(horizon=8)
    trajectories = random_trajectories(task, 6, generator)
    reward = plane_reward(task, -40.0 * torch.ones(25, dtype=torch.float64), 0.01)
    lin = linearize(task, trajectories)
    inputs = input_derivatives(task, task.rollout(trajectories.starts, trajectories.controls))
    stage = stage_derivatives(reward, inputs, trajectories.controls, create_graph=False)
    terms = laplace_terms(stage, lin)
    _, H = dense_action_hessian(stage, lin)
    min_eig = torch.linalg.eigvalsh(-H)[:, 0]
    assert torch.equal(terms.feasible, min_eig > 0)
    assert not bool(terms.feasible.all())


def dense_log_likelihood_plane(task, trajectories, w, c):
    """The summed Laplace log-likelihood from dense autograd Hessians, differentiable in w."""
    total = 0.0
    T, d_u = trajectories.controls.shape[1:]
    for i in range(len(trajectories)):

        def ret(u, w, i=i):
            states = task.rollout(trajectories.starts[i : i + 1], u.unsqueeze(0))
            z = task.reward_inputs(states)
            return (task.state_features(z) @ w + c * task.control_features(u.unsqueeze(0)).squeeze(-1)).sum()

        u = trajectories.controls[i]
        g = torch.func.grad(ret)(u, w).reshape(-1)
        H = torch.func.hessian(ret)(u, w).reshape(T * d_u, T * d_u)
        total = total + 0.5 * g @ torch.linalg.solve(H, g) + 0.5 * torch.logdet(-H)
    return total - 0.5 * len(trajectories) * T * d_u * math.log(2 * math.pi)


def test_parameter_gradient_matches_dense_autograd_on_the_plane(generator):
    task = Plane(horizon=10)
    trajectories = random_trajectories(task, 3, generator)
    model = LinearReward.for_task(task)
    likelihood = Likelihood(task, model, trajectories)
    w = (torch.randn(25, generator=generator, dtype=torch.float64) * 0.02).requires_grad_(True)
    structured = likelihood.terms({"state_weights": w}).log_likelihood
    assert bool(torch.isfinite(structured).all())
    (g_structured,) = torch.autograd.grad(structured.sum(), w)
    dense = dense_log_likelihood_plane(task, trajectories, w, 1.0)
    (g_dense,) = torch.autograd.grad(dense, w)
    assert_close(structured.sum(), dense)
    assert_close(g_structured, g_dense)


def test_arm_terms_and_gradient_match_dense_autograd(generator):
    # pytorch-kinematics chains do not work under torch.func: the dense Hessian is plain autograd.
    task = ArmIOC(links=3, horizon=5)
    trajectories = random_trajectories(task, 2, generator, scale=4.0)
    model = LinearReward.for_task(task)
    likelihood = Likelihood(task, model, trajectories)
    w = (torch.randn(25, generator=generator, dtype=torch.float64) * 0.05).requires_grad_(True)
    terms = likelihood.terms({"state_weights": w}, solve=True)
    assert bool(terms.feasible.all())
    (g_structured,) = torch.autograd.grad(terms.log_likelihood.sum(), w)

    T, d_u = 5, 3
    dense_total = 0.0
    for i in range(len(trajectories)):
        start = trajectories.starts[i : i + 1]

        def ret(u, start=start):
            states = task.rollout(start, u.reshape(1, T, d_u))
            z = task.reward_inputs(states, second_order=True)
            return (task.state_features(z) @ w).sum() - (u * u).sum()

        u = trajectories.controls[i].reshape(-1).clone().requires_grad_(True)
        H = torch.autograd.functional.hessian(ret, u, create_graph=True)
        (g,) = torch.autograd.grad(ret(u), u, create_graph=True)
        h = torch.linalg.solve(H, g)
        assert_close(terms.h[i].reshape(-1), h.detach())
        assert_close(terms.log_det[i], torch.logdet(-H).detach())
        dense_total = dense_total + 0.5 * g @ h + 0.5 * torch.logdet(-H)
    dense_total = dense_total - 0.5 * len(trajectories) * T * d_u * math.log(2 * math.pi)
    assert_close(terms.log_likelihood.sum().detach(), dense_total.detach())
    (g_dense,) = torch.autograd.grad(dense_total, w)
    assert_close(g_structured, g_dense)


def test_driving_jacobians_and_gauss_newton_hessian(generator):
    # Nonlinear dynamics: J from the per-step Jacobians is dx/du, and the structured solve is the
    # dense solve of J^T H_x J + H_u (the dynamics' second derivative left out, as the paper does).
    task = Driving(horizon=6, cars=2)
    trajectories = random_trajectories(task, 2, generator)
    lin = linearize(task, trajectories)
    for i in range(len(trajectories)):
        J = torch.autograd.functional.jacobian(
            lambda u, i=i: task.rollout(trajectories.starts[i : i + 1], u.unsqueeze(0))[0], trajectories.controls[i]
        )  # T x d_x x T x d_u
        built = torch.zeros_like(J)
        for t in range(6):
            for s in range(t + 1):
                block = lin.B[i, s]
                for k in range(s + 1, t + 1):
                    block = lin.A[i, k] @ block
                built[t, :, s, :] = block
        assert_close(built, J)
    reward = StageReward(
        lambda z: task.state_features(z) @ task.true_weights(),
        lambda u: task.true_control_reward(u) - 10 * (u * u).sum(-1),
    )
    stage = stage_derivatives(
        reward, input_derivatives(task, task.rollout(trajectories.starts, trajectories.controls)), trajectories.controls
    )
    g, H = dense_action_hessian(stage, lin)
    terms = laplace_terms(stage, lin, solve=True)
    for i in range(len(trajectories)):
        if bool(terms.feasible[i]):
            assert_close(terms.h[i].reshape(-1), torch.linalg.solve(H[i], g[i]))
            assert_close(terms.log_det[i], torch.logdet(-H[i]))


def test_gradcheck_linear_and_gp_likelihood(generator):
    task = Plane(horizon=4)
    trajectories = random_trajectories(task, 2, generator)
    linear = Likelihood(task, LinearReward.for_task(task), trajectories)
    w = (torch.randn(25, generator=generator, dtype=torch.float64) * 0.02).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda w: linear.profile({"state_weights": w}, 0.1).objective, (w,))

    inducing = task.sample_reward_inputs(6, generator=generator)
    gp = GPReward(inducing, task.control_features, control_dim=2)
    gp_likelihood = Likelihood(task, gp, trajectories)
    params = gp.initial_params()
    v = (torch.randn(6, generator=generator, dtype=torch.float64) * 0.05).requires_grad_(True)
    raw = params["raw_lengthscale"].clone().requires_grad_(True)

    def objective(v, raw):
        p = {"whitened": v, "raw_lengthscale": raw}
        return gp_likelihood.profile(p, 0.1).objective + gp.log_prior(p)

    assert torch.autograd.gradcheck(objective, (v, raw))


def test_gp_closed_form_derivatives_hold_on_inducing_inputs(generator):
    # Where z sits on an inducing input GPyTorch's clamped squared distance would lose the
    # Hessian under double backward; the closed form must still agree with a plain formula.
    inducing = torch.rand(5, 2, generator=generator, dtype=torch.float64) * 4
    gp = GPReward(inducing, lambda u: -(u * u).sum(-1, keepdim=True), control_dim=2, lengthscale=0.8)
    params = gp.initial_params()
    params["whitened"] = torch.randn(5, generator=generator, dtype=torch.float64)
    z = torch.cat([inducing, torch.rand(3, 2, generator=generator, dtype=torch.float64) * 4])
    gz, hz = gp.state_derivatives(params, z)
    alpha, _ = gp.factor(params)

    def plain(z):  # beta exp(-1/2 |z - Z|^2 / l^2) alpha, beta = 1
        d = z.unsqueeze(-2) - inducing
        return (torch.exp(-0.5 * (d * d).sum(-1) / 0.8**2) * alpha).sum(-1)

    for i in range(z.shape[0]):
        assert_close(gz[i], torch.func.grad(plain)(z[i]))
        assert_close(hz[i], torch.func.hessian(plain)(z[i]))
    assert_close(gp.state_reward(params, z), plain(z))


def test_likelihood_grows_without_bound_in_the_scale_and_the_profile_bounds_it():
    # Exactly stationary examples: zero controls on the plane, the true reward with no bumps near.
    task = Plane(horizon=6)
    starts = torch.tensor([[0.2, 9.8], [9.8, 0.2]], dtype=torch.float64)
    demos = Trajectories(starts, torch.zeros(2, 6, 2, dtype=torch.float64))
    model = LinearReward(lambda z: z[..., :1] * 0.0, task.control_features, input_dim=2, control_dim=2)
    likelihood = Likelihood(task, model, demos, scale_prior_mean=10.0)
    params = {"state_weights": torch.zeros(1, dtype=torch.float64)}
    values = [float(likelihood.log_likelihood(params, s)) for s in (1.0, 10.0, 100.0, 1000.0)]
    n = 2 * 6 * 2
    for a, b in itertools.pairwise(values):
        assert b - a == pytest.approx(0.5 * n * math.log(10.0))  # (n/2) log s: unbounded
    profile = likelihood.profile(params)
    assert float(profile.terms.quadratic.abs().max()) < 1e-12
    assert float(profile.scale) == pytest.approx(n * 10.0 / 2)  # s* = n s0 / 2 when q = 0
    # s* maximises log L(s) + log p(s) (checked on a grid around it).
    grid = torch.linspace(0.5, 1.5, 101, dtype=torch.float64) * profile.scale
    posterior = torch.stack([likelihood.log_likelihood(params, s) - s / 10.0 for s in grid])
    assert float(grid[posterior.argmax()]) == pytest.approx(float(profile.scale), rel=0.011)


def test_fit_from_an_infeasible_start_drives_the_dummy_to_zero(generator):
    task = Plane(horizon=8)
    from rewardgp.irl.trajopt import demonstrations

    demos = demonstrations(task, 6, optimal="local", generator=generator)
    model = LinearReward.for_task(task)
    likelihood = Likelihood(task, model, demos)
    init = {"state_weights": -0.3 * torch.ones(25, dtype=torch.float64)}  # strongly convex bumps
    assert not bool(likelihood.terms(init).feasible.all())
    theta_r = find_feasible_dummy(likelihood, init)
    assert bool(likelihood.terms(init, theta_r / 2).feasible.all())
    assert not bool(likelihood.terms(init, theta_r / 4).feasible.all())
    result = fit(task, model, demos, init=init, max_iter=40, scale_prior_mean=10.0)
    assert result.theta_r <= 1e-5
    assert len(result.rounds) >= 2 and result.rounds[-1].theta_r < 1e-3 * result.rounds[0].theta_r
    # The multiplier only ever pushes theta_r down, and mu never shrinks.
    assert all(b.lam <= a.lam and b.mu >= a.mu for a, b in itertools.pairwise(result.rounds))
    assert math.isfinite(result.log_likelihood)
    assert float(result.params["state_weights"].abs().max()) < 10.0


def test_same_seed_same_fit(generator):
    task = Plane(horizon=6)
    from rewardgp.irl.trajopt import demonstrations

    demos = demonstrations(task, 3, optimal="local", generator=torch.Generator().manual_seed(3))
    runs = [
        fit(
            task,
            GPReward.for_task(task, demos, num_inducing=8, generator=torch.Generator().manual_seed(1)),
            demos,
            max_iter=20,
        )
        for _ in range(2)
    ]
    assert torch.equal(runs[0].params["whitened"], runs[1].params["whitened"])
    assert runs[0].log_likelihood == runs[1].log_likelihood


def test_bad_input_raises_clear_errors():
    task = Plane(horizon=4)
    with pytest.raises(ValueError, match="same number of trajectories"):
        Trajectories(torch.zeros(2, 2, dtype=torch.float64), torch.zeros(3, 4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"controls must have the dtype of starts \(torch.float64\)"):
        Trajectories(torch.zeros(2, 2, dtype=torch.float64), torch.zeros(2, 4, 2, dtype=torch.float32))
    with pytest.raises(ValueError, match="controls must be finite"):
        Trajectories(torch.zeros(1, 2, dtype=torch.float64), torch.full((1, 4, 2), math.nan, dtype=torch.float64))
    demos = Trajectories(torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="d_x = 2"):
        Likelihood(task, LinearReward.for_task(task), demos)
    with pytest.raises(ValueError, match="ScaleKernel over an RBFKernel"):
        from gpytorch.kernels import MaternKernel, ScaleKernel

        GPReward(torch.zeros(3, 2), task.control_features, control_dim=2, kernel=ScaleKernel(MaternKernel()))
    with pytest.raises(ValueError, match="scale_prior_mean"):
        ok = Trajectories(torch.zeros(1, 2, dtype=torch.float64), torch.zeros(1, 4, 2, dtype=torch.float64))
        Likelihood(task, LinearReward.for_task(task), ok, scale_prior_mean=0.0)


def test_fit_shows_progress_and_passes_each_objective_value(generator, capsys):
    task = Plane(horizon=4)
    demos = random_trajectories(task, 3, generator, scale=0.2)
    model = LinearReward.for_task(task, weight_prior_std=1.0)
    seen = []
    result = fit(task, model, demos, max_iter=15, progress=True, callback=lambda i, v: seen.append((i, v)))
    assert "continuous IOC" in capsys.readouterr().err
    assert len(result.rounds) == 1  # a feasible start: no dummy, one round
    assert [i for i, _ in seen] == list(range(result.evaluations))
    assert seen[-1][1] == result.objective
    # The objective is the profiled likelihood plus the reward's log prior at the result.
    likelihood = Likelihood(task, model, demos)
    with torch.no_grad():
        expected = likelihood.profile(result.params).objective + model.log_prior(result.params)
    assert result.objective == pytest.approx(float(expected), rel=1e-12)


@pytest.mark.parametrize("horizon", [1, 2])
def test_noisy_laplace_likelihood_is_the_noise_integral_of_the_maxent_density(horizon):
    # An exactly quadratic reward in the controls (linear dynamics x_t = a x_{t-1} + b u_t, one
    # state and one control, quadratic stage reward): the MaxEnt density exp(s r(u*)) / Z is
    # Gaussian and the Laplace expansion exact, so the closed form must equal the density of
    # u = u* + eps, eps ~ N(0, sigma^2 I), integrated over u* on a grid.
    from rewardgp.irl.ioc import Linearization, StageDerivatives, noisy_laplace_log_likelihood

    g_ = torch.Generator().manual_seed(horizon)
    shape = (1, horizon, 1)
    stage = StageDerivatives(
        gx=torch.randn(shape, generator=g_, dtype=torch.float64),
        gu=torch.randn(shape, generator=g_, dtype=torch.float64),
        hxx=-(0.5 + torch.rand(1, horizon, 1, 1, generator=g_, dtype=torch.float64)),
        huu=-(1.0 + torch.rand(1, horizon, 1, 1, generator=g_, dtype=torch.float64)),
    )
    lin = Linearization(
        A=torch.full((1, horizon, 1, 1), 0.9, dtype=torch.float64),
        B=torch.full((1, horizon, 1, 1), 0.7, dtype=torch.float64),
    )
    g, H = dense_action_hessian(stage, lin)
    g, H = g[0], H[0]
    for scale, sigma in ((3.0, 0.4), (0.7, 1.3), (20.0, 0.05)):
        closed, feasible = noisy_laplace_log_likelihood(stage, lin, noise=sigma, scale=scale)
        assert bool(feasible.all())
        # u* - u on a grid around the MaxEnt mean -H^-1 g, +-9 of the wider standard deviation.
        mean = -torch.linalg.solve(H, g)
        spread = 9.0 * max(sigma, float(torch.linalg.eigvalsh(-scale * H).min()) ** -0.5)
        ticks = [torch.linspace(float(m) - spread, float(m) + spread, 801 if horizon == 1 else 301) for m in mean]
        grid = torch.stack(torch.meshgrid(*ticks, indexing="ij"), -1).reshape(-1, horizon).to(torch.float64)
        cell = math.prod(float(t[1] - t[0]) for t in ticks)
        log_maxent = scale * (grid @ g + 0.5 * ((grid @ H) * grid).sum(-1))
        log_maxent = log_maxent - torch.logsumexp(log_maxent, 0) - math.log(cell)
        log_noise = -0.5 * (grid * grid).sum(-1) / sigma**2 - horizon * math.log(sigma * math.sqrt(2 * math.pi))
        numeric = torch.logsumexp(log_maxent + log_noise, 0) + math.log(cell)
        assert float(closed[0]) == pytest.approx(float(numeric), abs=1e-6)
    # As sigma -> 0 it is eq. 4 for the reward s r; it never exceeds the noise's own density.
    exact = laplace_terms(StageDerivatives(*(2.0 * t for t in (stage.gx, stage.gu, stage.hxx, stage.huu))), lin)
    tiny, _ = noisy_laplace_log_likelihood(stage, lin, noise=1e-7, scale=2.0)
    assert float(tiny[0]) == pytest.approx(float(exact.log_likelihood[0]), abs=1e-5)
    for scale in (1.0, 1e3, 1e9):
        value, _ = noisy_laplace_log_likelihood(stage, lin, noise=0.5, scale=scale)
        assert float(value[0]) <= -horizon * math.log(0.5 * math.sqrt(2 * math.pi)) + 1e-9


def test_noisy_likelihood_gradients_and_fit_with_noise(generator):
    from rewardgp.irl.ioc import noisy_laplace_log_likelihood
    from rewardgp.irl.trajopt import demonstrations

    task = Plane(horizon=5)
    demos = demonstrations(task, 3, optimal="local", generator=generator)
    demos = Trajectories(demos.starts, demos.controls + 0.02 * torch.randn(demos.controls.shape, generator=generator))
    model = LinearReward.for_task(task)
    likelihood = Likelihood(task, model, demos, noise=0.05)
    w = (0.01 * torch.randn(25, generator=generator, dtype=torch.float64)).requires_grad_(True)
    log_s = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w, s: likelihood.noisy({"state_weights": w}, s, 0.1).objective, (w, log_s))
    stage = likelihood.stage({"state_weights": w.detach()})
    with pytest.raises(ValueError, match="noise"):
        noisy_laplace_log_likelihood(stage, likelihood.lin, noise=0.0, scale=1.0)
    with pytest.raises(ValueError, match="noise"):
        Likelihood(task, model, demos, noise=-1.0)
    result = fit(task, model, demos, noise=0.05, max_iter=30)
    assert math.isfinite(result.log_likelihood) and result.scale > 0
    assert "log_scale" not in result.params


def test_noisy_likelihood_is_the_same_from_any_expansion_point_of_a_quadratic_reward():
    # For a reward quadratic in the actions the Laplace expansions are exact at any point: the
    # likelihood with the derivatives taken at u_bar = u + delta (offset = -delta) must equal the
    # one at the seen u. Linear dynamics x_t = a x_{t-1} + b u_t, one state and one control.
    from rewardgp.irl.ioc import Linearization, StageDerivatives, noisy_laplace_log_likelihood

    g_ = torch.Generator().manual_seed(5)
    N, T = 2, 6
    stage = StageDerivatives(
        gx=torch.randn(N, T, 1, generator=g_, dtype=torch.float64),
        gu=torch.randn(N, T, 1, generator=g_, dtype=torch.float64),
        hxx=-(0.5 + torch.rand(N, T, 1, 1, generator=g_, dtype=torch.float64)),
        huu=-(1.0 + torch.rand(N, T, 1, 1, generator=g_, dtype=torch.float64)),
    )
    a, b = 0.9, 0.7
    lin = Linearization(
        A=torch.full((N, T, 1, 1), a, dtype=torch.float64), B=torch.full((N, T, 1, 1), b, dtype=torch.float64)
    )
    delta = 0.3 * torch.randn(N, T, 1, generator=g_, dtype=torch.float64)
    dx, shifts = torch.zeros(N, 1, dtype=torch.float64), []
    for t in range(T):
        dx = a * dx + b * delta[:, t]
        shifts.append(dx)
    dx = torch.stack(shifts, 1)
    moved = StageDerivatives(
        gx=stage.gx + (stage.hxx @ dx.unsqueeze(-1)).squeeze(-1),
        gu=stage.gu + (stage.huu @ delta.unsqueeze(-1)).squeeze(-1),
        hxx=stage.hxx,
        huu=stage.huu,
    )
    for scale, sigma in ((3.0, 0.4), (40.0, 0.05)):
        here, _ = noisy_laplace_log_likelihood(stage, lin, noise=sigma, scale=scale)
        there, ok = noisy_laplace_log_likelihood(moved, lin, noise=sigma, scale=scale, offset=-delta)
        assert bool(ok.all())
        assert_close(there, here, 1e-10)
    with pytest.raises(ValueError, match="offset"):
        noisy_laplace_log_likelihood(stage, lin, noise=0.1, scale=1.0, offset=delta[:, :-1])


def test_denoise_finds_the_mode_and_recovers_clean_examples():
    # Locally optimal plane examples under the true reward, perturbed by control noise: under the
    # true reward with a large scale the mode of s r(u*) - ||u - u*||^2 / (2 sigma^2) is near the
    # clean controls, far nearer than the seen ones, and the gradient there vanishes.
    from rewardgp.irl.ioc import denoise
    from rewardgp.irl.trajopt import demonstrations

    task = Plane(horizon=8)
    clean = demonstrations(task, 4, optimal="local", restarts=2, generator=torch.Generator().manual_seed(3))
    eps = 0.05 * torch.randn(clean.controls.shape, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    demos = Trajectories(clean.starts, clean.controls + eps)
    model = LinearReward.for_task(task)
    w = torch.zeros(25, dtype=torch.float64)
    w[12], w[[6, 8, 16, 18]] = 10 / 40, -15 / 40
    params = {"state_weights": w}
    likelihood = Likelihood(task, model, demos, noise=0.05)
    scale = 1e5
    u = denoise(likelihood, params, scale=scale)
    assert float((u - clean.controls).norm()) < 0.05 * float(eps.norm())
    at = Likelihood(task, model, demos, noise=0.05, expansion=u)
    stage = at.stage(params)
    d = 1.0 / (scale * 0.05**2)
    gradient = action_gradient(stage, at.lin) + d * (demos.controls - u)
    assert float(gradient.abs().max()) < 1e-6
    # At scale -> 0 the reward does not matter: the mode is the seen controls.
    assert_close(denoise(likelihood, params, scale=1e-9), demos.controls, 1e-6)
    with pytest.raises(ValueError, match="noise"):
        Likelihood(task, model, demos, expansion=u)


def test_protocol_with_noisy_examples_assumes_their_noise_and_denoises_by_default():
    from rewardgp.experiments.ioc import DENOISE_ROUNDS, IOCExperiment, run_protocol

    small = {"task_options": {"horizon": 4}, "demos": 2, "test_starts": 2, "restarts": 1, "max_iter": 5}
    out = run_protocol(IOCExperiment(noise=0.05, progress=False, **small))
    assert out.summary["likelihood_noise"] == 0.05
    assert out.summary["denoise_rounds"] == out.result.denoise_rounds == DENOISE_ROUNDS
    assert out.model.weight_prior_std == LinearReward.noisy_weight_prior_std
    assert out.result.expansion is not None and out.result.expansion.shape == out.demos.controls.shape
    exact = run_protocol(IOCExperiment(progress=False, **small))
    assert exact.summary["likelihood_noise"] == 0.0 and exact.result.denoise_rounds == 0
    assert exact.model.weight_prior_std is None and exact.result.expansion is None
    # The callback counts evaluations over every refit; the result's figures are the last fit's.
    seen = []
    task = Plane(horizon=4)
    model = LinearReward.for_task(task, weight_prior_std=1.0)
    result = fit(
        task, model, out.demos, noise=0.05, denoise_rounds=2, max_iter=5, callback=lambda i, v: seen.append((i, v))
    )
    assert result.denoise_rounds == 2
    assert [i for i, _ in seen] == list(range(result.evaluations))
    assert seen[-1][1] == result.objective
    with pytest.raises(ValueError, match="denoise_rounds"):
        IOCExperiment(denoise_rounds=-1)
    with pytest.raises(ValueError, match="denoise_rounds"):
        fit(Plane(horizon=3), LinearReward.for_task(Plane(horizon=3)), exact.demos, denoise_rounds=-1)

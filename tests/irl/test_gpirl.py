"""GPIRL: the kernel of the reference code, the objective's gradient, and learning that
MaxEnt cannot do on objectworld."""

import math

import pytest
import torch

from rewardgp.irl.demonstrations import Demonstration, sample_demonstrations
from rewardgp.irl.gpirl import GPIRLConfig, gpirl, inducing_states
from rewardgp.irl.maxent import maxent_irl
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import soft_value_iteration
from rewardgp.models.kernels import GPIRLKernel
from rewardgp.tasks.objectworld import objectworld


def test_kernel_matches_the_reference_formula(generator):
    x_u = torch.randn(4, 3, generator=generator, dtype=torch.float64)
    x_f = torch.randn(6, 3, generator=generator, dtype=torch.float64)
    lam = torch.tensor([0.5, 2.0, 0.1], dtype=torch.float64)
    beta, noise = 3.0, 0.05
    k_uu, k_uf = (
        GPIRLKernel(3)
        .double()
        .matrices(x_u, x_f, log_inverse_widths=lam.log(), log_signal=torch.tensor(math.log(beta)), noise=noise)
    )
    damp = math.exp(-0.5 * noise * float(lam.sum()))
    for i in range(4):
        for j in range(4):
            diff = x_u[i] - x_u[j]
            k = beta * math.exp(-0.5 * float((diff * lam * diff).sum()))
            assert float(k_uu[i, j]) == pytest.approx(k if i == j else damp * k, rel=1e-12)
        for j in range(6):
            diff = x_u[i] - x_f[j]
            assert float(k_uf[i, j]) == pytest.approx(damp * beta * math.exp(-0.5 * float((diff * lam * diff).sum())))


def test_inducing_states_are_the_demonstrated_ones_plus_random_others(generator):
    demos = Demonstration(states=torch.tensor([[3, 3, 7], [9, 1, 3]]), actions=torch.zeros(2, 3, dtype=torch.long))
    chosen = inducing_states(demos, 50, count=10, generator=generator)
    assert chosen.numel() == 10 and set([1, 3, 7, 9]) <= set(chosen.tolist())
    assert torch.equal(chosen, chosen.sort().values) and chosen.unique().numel() == 10
    assert inducing_states(demos, 50, count=2, generator=generator).tolist() == [1, 3, 7, 9]


def _world_and_demos(size, demos, seed):
    g = torch.Generator().manual_seed(seed)
    world = objectworld(size, generator=g)
    expert = soft_value_iteration(world.mdp, world.reward).policy
    return world, sample_demonstrations(world.mdp, expert, num_trajectories=demos, horizon=8, generator=g), g


def test_gpirl_beats_maxent_on_objectworld():
    # N = 10, 32 demonstrations of 8 steps: the reward is a logical function of the
    # distance features, which GPIRL's kernel can represent and a linear reward cannot.
    world, demos, g = _world_and_demos(10, 32, seed=0)
    gp = gpirl(world.mdp, world.features, demos, generator=g)
    me = maxent_irl(world.mdp, world.features, demos)
    evd_gp = float(expected_value_difference(world.mdp, world.reward, gp.reward))
    evd_me = float(expected_value_difference(world.mdp, world.reward, me.reward))
    evd_zero = float(expected_value_difference(world.mdp, world.reward, torch.zeros_like(world.reward)))
    assert evd_gp < 0.5 * evd_me
    assert evd_gp < 0.05 * evd_zero
    # Transfer: the learned GP reward read off a new world's features.
    other = objectworld(10, generator=torch.Generator().manual_seed(11))
    evd_transfer = float(expected_value_difference(other.mdp, other.reward, gp.reward_for(other.features)))
    evd_transfer_zero = float(expected_value_difference(other.mdp, other.reward, torch.zeros_like(other.reward)))
    assert evd_transfer < 0.5 * evd_transfer_zero
    assert len(gp.start_values) == 6 and gp.log_posterior >= max(gp.start_values) - 1e-6


def test_same_seed_same_result():
    config = GPIRLConfig(initial_rewards=2, inducing_count=12)
    results = []
    for _ in range(2):
        world, demos, g = _world_and_demos(6, 6, seed=5)
        results.append(gpirl(world.mdp, world.features, demos, config=config, generator=g))
    assert torch.equal(results[0].reward, results[1].reward)
    assert torch.equal(results[0].inducing_states, results[1].inducing_states)


def test_log_posterior_gradient_matches_finite_differences():
    # The fitted objective, rebuilt here from the result, differentiated by autograd
    # (implicit through soft value iteration) against central differences.
    world, demos, g = _world_and_demos(5, 4, seed=2)
    config = GPIRLConfig(initial_rewards=1, inducing_count=8, restart_max_iter=3, final_max_iter=3)
    result = gpirl(world.mdp, world.features, demos, config=config, generator=g)
    from rewardgp.irl.gpirl import _safe_inverse
    from rewardgp.irl.maxent import SoftLikelihood

    kernel = GPIRLKernel(world.features.shape[1]).double()
    likelihood = SoftLikelihood(world.mdp, demos, tolerance=1e-13)

    def objective(u, log_widths, log_signal):
        k_uu, k_uf = kernel.matrices(
            result.inducing_features, world.features, log_inverse_widths=log_widths, log_signal=log_signal, noise=0.01
        )
        alpha, half_log_det, k_inv = _safe_inverse(k_uu, u)
        return likelihood(k_uf.T @ alpha) - 0.5 * u @ alpha - half_log_det - 0.5 * (k_inv**2).sum()

    args = (
        result.inducing_values.clone().requires_grad_(),
        result.inverse_widths.log().clone().requires_grad_(),
        torch.tensor(math.log(result.signal_variance), dtype=torch.float64, requires_grad=True),
    )
    assert torch.autograd.gradcheck(objective, args, eps=1e-6, atol=1e-4)


def test_kernel_stays_finite_for_extreme_ard_weights(generator):
    # The sparsity prior drives some log lambda_i towards -inf, and line searches try wild
    # points; the kernel and its gradient must stay finite (the reference clamps lambda).
    x = torch.randn(5, 3, generator=generator, dtype=torch.float64)
    log_widths = torch.tensor([-2000.0, 0.3, 900.0], dtype=torch.float64, requires_grad=True)
    log_signal = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    k_uu, k_uf = (
        GPIRLKernel(3).double().matrices(x, x, log_inverse_widths=log_widths, log_signal=log_signal, noise=0.01)
    )
    assert torch.isfinite(k_uu).all() and torch.isfinite(k_uf).all()
    (k_uu.sum() + k_uf.sum()).backward()
    assert torch.isfinite(log_widths.grad).all() and torch.isfinite(log_signal.grad).all()


def test_gpirl_shows_progress_and_passes_each_objective_value(capsys):
    world, demos, g = _world_and_demos(5, 4, seed=2)
    config = GPIRLConfig(initial_rewards=2, inducing_count=8, restart_max_iter=3, final_max_iter=3)
    seen = []
    result = gpirl(
        world.mdp, world.features, demos, config=config, generator=g, progress=True, callback=lambda *a: seen.append(a)
    )
    assert "GPIRL" in capsys.readouterr().err
    evaluations = [(i, v) for stage, i, v in seen if stage == "evaluation"]
    assert [i for i, _ in evaluations] == list(range(len(evaluations)))
    # The finishing run's evaluations come last, negated: the log posterior; the last is the result's.
    finish = [-v for v in result.optimization.values]
    assert [v for _, v in evaluations[-len(finish) :]] == finish
    assert evaluations[-1][1] == result.log_posterior
    assert [stage for stage, _, _ in seen if stage != "evaluation"] == ["start", "start", "reset", "final"]

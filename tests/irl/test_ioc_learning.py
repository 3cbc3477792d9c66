"""Continuous IOC learns the plane's reward from locally optimal examples (Levine and Koltun
2012, section 7): thresholds a broken learner cannot reach, set against a reward that knows only
the control cost."""

import torch

from rewardgp.irl.ioc import GPReward, LinearReward, StageReward, fit
from rewardgp.irl.maxent import discretized_maxent
from rewardgp.irl.trajopt import demonstrations, reward_loss
from rewardgp.tasks.plane import Plane

TASK = Plane()


def examples():
    return demonstrations(TASK, 16, optimal="local", generator=torch.Generator().manual_seed(0))


def losses(reward, starts):
    return reward_loss(TASK, reward, starts, restarts=4, generator=torch.Generator().manual_seed(2))


def test_linear_reward_recovers_the_plane_from_locally_optimal_examples():
    demos = examples()
    result = fit(TASK, LinearReward.for_task(TASK), demos)
    w = result.params["state_weights"].reshape(5, 5)
    # In units of the control cost (40): the peak 10/40, the pits -15/40, on the grid's centres.
    assert abs(float(w[2, 2]) - 0.25) < 0.03
    for i, j in ((1, 1), (1, 3), (3, 1), (3, 3)):
        assert abs(float(w[i, j]) + 0.375) < 0.04
    test = TASK.sample_starts(16, generator=torch.Generator().manual_seed(1))
    learned = losses(result.reward, test)
    flat = losses(StageReward(lambda z: z[..., 0] * 0.0, TASK.true_control_reward), test)
    assert flat.relative > 0.5  # doing nothing loses much of what the true reward gets
    assert learned.relative < 0.05
    assert losses(result.reward, demos.starts).relative < 0.05


def test_gp_reward_learns_the_plane_from_positions():
    demos = examples()
    model = GPReward.for_task(TASK, demos, num_inducing=36, generator=torch.Generator().manual_seed(1))
    result = fit(TASK, model, demos, max_iter=200)
    test = TASK.sample_starts(16, generator=torch.Generator().manual_seed(1))
    learned = losses(result.reward, test)
    flat = losses(StageReward(lambda z: z[..., 0] * 0.0, TASK.true_control_reward), test)
    assert learned.relative < 0.25 * flat.relative
    assert losses(result.reward, demos.starts).relative < 0.2


def test_gp_reward_with_the_default_inducing_inputs_learns_the_plane():
    # 64 inducing inputs and the default prior, as the trainer runs it. With the GP term at
    # value_std = 1 this fit grew peaks where examples rest on flat ground (relative loss 1.78
    # from the examples' starts and 2.05 from the test starts).
    demos = demonstrations(TASK, 16, optimal="local", generator=torch.Generator().manual_seed(1))
    model = GPReward.for_task(TASK, demos, generator=torch.Generator().manual_seed(1))
    result = fit(TASK, model, demos)
    test = TASK.sample_starts(16, generator=torch.Generator().manual_seed(3))
    assert losses(result.reward, demos.starts).relative < 0.2
    assert losses(result.reward, test).relative < 0.6


def test_discretised_maxent_fits_the_discretised_plane():
    # The baseline runs end to end on a coarse grid and raises the likelihood above a flat reward.
    demos = demonstrations(Plane(horizon=6), 4, optimal="local", generator=torch.Generator().manual_seed(0))
    task = Plane(horizon=6)
    discrete = task.discretize(cells=8, action_cells=3)
    result = discretized_maxent(discrete, task, demos, max_iter=50)
    assert torch.isfinite(result.weights).all()
    flat = discretized_maxent(discrete, task, demos, max_iter=0)
    assert result.log_likelihood > flat.log_likelihood


def test_gp_reward_learns_the_plane_on_every_one_of_several_seeds():
    # Seeds 10-12 were not used to choose anything (development used 0-7, the benchmark 100-107).
    # A reward that knows only the control cost loses more than half of the true-optimal return.
    for seed in (10, 11, 12):
        demos = demonstrations(TASK, 16, optimal="local", generator=torch.Generator().manual_seed(seed))
        model = GPReward.for_task(TASK, demos, num_inducing=36, generator=torch.Generator().manual_seed(seed))
        result = fit(TASK, model, demos, max_iter=200)
        test = TASK.sample_starts(12, generator=torch.Generator().manual_seed(100 + seed))
        evaluate = torch.Generator().manual_seed(200 + seed)
        learned = reward_loss(TASK, result.reward, test, restarts=3, generator=evaluate)
        flat = StageReward(lambda z: z[..., 0] * 0.0, TASK.true_control_reward)
        evaluate = torch.Generator().manual_seed(200 + seed)
        baseline = reward_loss(TASK, flat, test, restarts=3, generator=evaluate, optimal_paths=learned.optimal_paths)
        assert baseline.relative > 0.5
        assert learned.relative < 0.4, (seed, learned.relative)

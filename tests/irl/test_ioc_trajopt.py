"""Making IOC examples and scoring learned rewards: each optimisation shows its progress."""

import torch

from rewardgp.irl.ioc import StageReward
from rewardgp.irl.trajopt import demonstrations, reward_loss, task_reward
from rewardgp.tasks.plane import Plane


def test_examples_and_the_reward_loss_show_progress(capsys):
    task = Plane(horizon=4)
    demos = demonstrations(task, 2, optimal="local", generator=torch.Generator().manual_seed(0), progress=True)
    assert "IOC examples (2, locally optimal)" in capsys.readouterr().err
    flat = StageReward(lambda z: z[..., 0] * 0.0, task.true_control_reward)
    loss = reward_loss(task, flat, demos.starts, restarts=2, generator=torch.Generator().manual_seed(1), progress=True)
    err = capsys.readouterr().err
    assert "the true reward's paths" in err and "the learned reward's paths" in err
    # From the same initial controls the true reward's own paths lose nothing; staying put (the
    # flat reward's optimum) cannot beat paths optimised from zero controls under the true reward.
    same = reward_loss(
        task, task_reward(task), demos.starts, restarts=2, generator=torch.Generator().manual_seed(1), progress=False
    )
    assert same.loss == 0.0
    assert bool((loss.optimal_return >= loss.learned_return).all())


def test_stage_derivatives_in_state_are_the_chain_rules():
    from rewardgp.irl.ioc import input_derivatives, stage_derivatives
    from rewardgp.irl.trajopt import stage_derivatives_in_state
    from rewardgp.tasks.driving import Driving

    task = Driving(horizon=6)
    g = torch.Generator().manual_seed(3)
    starts, controls = task.sample_starts(3, generator=g), task.sample_controls(3, generator=g)
    states = task.rollout(starts, controls)
    truth = task_reward(task)
    ours = stage_derivatives_in_state(task, truth, states, controls)
    chain = stage_derivatives(truth, input_derivatives(task, states), controls, create_graph=False)
    for name in ("gx", "gu", "hxx", "huu"):
        torch.testing.assert_close(getattr(ours, name), getattr(chain, name), rtol=1e-10, atol=1e-10)


def test_newton_polish_never_loses_and_leaves_each_path_stationary():
    from rewardgp.irl.ioc import Trajectories, action_gradient, linearize
    from rewardgp.irl.trajopt import newton_polish, optimize_controls, stage_derivatives_in_state
    from rewardgp.tasks.driving import Driving

    task = Driving(horizon=8)
    g = torch.Generator().manual_seed(4)
    starts = task.sample_starts(4, generator=g)
    truth = task_reward(task)
    rough = Trajectories(
        starts,
        optimize_controls(
            task, truth, starts, task.sample_controls(4, generator=g), max_iter=5, newton_steps=0, progress=False
        ),
    )
    polished = newton_polish(task, truth, rough, steps=40, progress=False)
    with torch.no_grad():
        before, after = truth.returns(task, rough), truth.returns(task, polished)
    assert bool((after >= before).all()) and bool((after > before).any())
    states = task.rollout(starts, polished.controls)
    stage = stage_derivatives_in_state(task, truth, states, polished.controls)
    gradient = action_gradient(stage, linearize(task, polished)).abs().amax((1, 2))
    assert float(gradient.max()) < 1e-5
    # A stationary path is done at once: polishing again changes nothing.
    again = newton_polish(task, truth, polished, steps=5, progress=False)
    assert torch.equal(again.controls, polished.controls)

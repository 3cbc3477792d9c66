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

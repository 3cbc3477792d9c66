import math

import matplotlib
import numpy as np
import pytest
import torch

from rewardgp.tasks.base import Rollouts
from rewardgp.tasks.via_point import ViaPointTask, optimise_policy_mean

matplotlib.use("Agg")


def planar_ee(q: torch.Tensor) -> torch.Tensor:
    """Closed-form end effector of the five 1 m links."""
    angles = torch.cumsum(q, dim=-1)
    return torch.stack([torch.cos(angles).sum(-1), torch.sin(angles).sum(-1)], dim=-1)


@pytest.fixture(scope="module")
def task() -> ViaPointTask:
    return ViaPointTask()


def hold_still(task: ViaPointTask, n: int) -> torch.Tensor:
    """Parameters whose DMP goals are the start posture and whose weights are zero."""
    blocks = torch.zeros(n, task.joints, 1 + task.basis, dtype=torch.float64)
    blocks[:, :, 0] = task.start_posture
    return blocks.reshape(n, -1)


def test_dimensions(task, generator):
    assert (task.context_dim, task.parameter_dim, task.outcome_dim) == (2, 30, 5)
    assert len(task.outcome_names) == 5
    contexts = task.sample_contexts(500, generator=generator)
    assert contexts.shape == (500, 2) and contexts.dtype == torch.float64
    assert (contexts >= task.via_box[0]).all() and (contexts <= task.via_box[1]).all()
    # uniform: the mean is near the box centre, and every quarter of the box is visited
    torch.testing.assert_close(contexts.mean(0), task.via_box.mean(0), atol=0.1, rtol=0)
    features = task.context_features(contexts)
    assert features.shape == (500, 3)
    assert (features[:, 0] == 1).all() and features[:, 1:].abs().max() <= 1
    torch.testing.assert_close(
        task.context_features(task.via_box)[:, 1:], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]).double()
    )


def test_holding_still_by_hand(task, generator):
    contexts = task.sample_contexts(3, generator=generator)
    rollouts = task.execute(contexts, hold_still(task, 3))
    assert rollouts.paths.shape == (3, 101, 5)
    torch.testing.assert_close(rollouts.paths, task.start_posture.expand(3, 101, 5))
    ee = planar_ee(task.start_posture)
    torch.testing.assert_close(rollouts.outcomes[:, :2], ee - contexts, atol=1e-6, rtol=0)
    torch.testing.assert_close(rollouts.outcomes[:, 2:4], (ee - task.goal).expand(3, 2), atol=1e-6, rtol=0)
    assert rollouts.outcomes[:, 4].abs().max() < 1e-20  # zero up to rounding
    # R = -(|o_via|^2 + |o_goal|^2 + 0.005 * effort)
    expected = -(((ee - contexts) ** 2).sum(-1) + ((ee - task.goal) ** 2).sum(-1))
    torch.testing.assert_close(task.true_reward(rollouts), expected, atol=1e-5, rtol=0)


def test_moving_the_first_joint_rotates_the_arm(task):
    parameters = hold_still(task, 1)
    parameters[0, 0] = task.start_posture[0] + 1.0  # joint 1's goal one radian further
    rollouts = task.execute(torch.tensor([[0.5, 3.5]], dtype=torch.float64), parameters)
    q1 = rollouts.paths[0, :, 0] - task.start_posture[0]
    torch.testing.assert_close(rollouts.paths[0, :, 1:], task.start_posture[1:].expand(101, 4), atol=1e-12, rtol=0)
    ee0 = planar_ee(task.start_posture)

    def rotated(angle):
        c, s = math.cos(angle), math.sin(angle)
        return torch.tensor([[c, -s], [s, c]], dtype=torch.float64) @ ee0

    via = rotated(float(q1[task.via_step]))
    end = rotated(float(q1[-1]))
    torch.testing.assert_close(rollouts.outcomes[0, :2], via - torch.tensor([0.5, 3.5]).double(), atol=1e-6, rtol=0)
    torch.testing.assert_close(rollouts.outcomes[0, 2:4], end - task.goal, atol=1e-6, rtol=0)
    assert 0.9 < float(q1[-1]) < 1.0  # the filtered DMP nearly arrives within 1 s


def test_outcomes_against_the_path(task, generator):
    W0, Sigma0 = task.initial_policy()
    contexts = task.sample_contexts(4, generator=generator)
    parameters = task.context_features(contexts) @ W0.T + torch.randn(4, 30, generator=generator).double() @ (
        torch.linalg.cholesky(Sigma0).T
    )
    rollouts = task.execute(contexts, parameters)
    q = rollouts.paths
    torch.testing.assert_close(rollouts.outcomes[:, :2], planar_ee(q[:, 50]) - contexts, atol=1e-6, rtol=0)
    torch.testing.assert_close(rollouts.outcomes[:, 2:4], planar_ee(q[:, -1]) - task.goal, atol=1e-6, rtol=0)
    # effort from the path alone: semi-implicit Euler's accelerations are second differences,
    # with the movement at rest before the start
    dt = 0.01
    padded = torch.cat([q[:, :1], q], dim=1)
    acc = (padded[:, 2:] - 2 * padded[:, 1:-1] + padded[:, :-2]) / dt**2  # samples 0 .. T - 2
    torch.testing.assert_close(rollouts.outcomes[:, 4], dt * (acc**2).sum(dim=(1, 2)), rtol=1e-7, atol=1e-6)
    # the true reward of these outcomes, by hand
    o = rollouts.outcomes
    expected = -((o[:, 0] ** 2 + o[:, 1] ** 2) + (o[:, 2] ** 2 + o[:, 3] ** 2) + 0.005 * o[:, 4])
    torch.testing.assert_close(task.true_reward(rollouts), expected)


def test_execute_is_deterministic_and_batched(task, generator):
    W0, _ = task.initial_policy()
    contexts = task.sample_contexts(5, generator=generator)
    parameters = task.context_features(contexts) @ W0.T + 0.1 * torch.randn(5, 30, generator=generator).double()
    a = task.execute(contexts, parameters)
    b = task.execute(contexts, parameters)
    assert torch.equal(a.outcomes, b.outcomes) and torch.equal(a.paths, b.paths)
    one_by_one = Rollouts.cat([task.execute(contexts[i : i + 1], parameters[i : i + 1]) for i in range(5)])
    torch.testing.assert_close(a.outcomes, one_by_one.outcomes)


def test_gradcheck_execute(task, generator):
    contexts = task.sample_contexts(2, generator=generator)
    W0, _ = task.initial_policy()
    parameters = task.context_features(contexts) @ W0.T + 0.1 * torch.randn(2, 30, generator=generator).double()
    parameters.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: task.execute(contexts, p).outcomes, (parameters,))


def test_initial_policy_is_sensible(task, generator):
    W0, Sigma0 = task.initial_policy()
    assert W0.shape == (30, 3) and Sigma0.shape == (30, 30)
    assert torch.linalg.eigvalsh(Sigma0).min() > 0
    contexts = task.sample_contexts(20, generator=generator)
    rollouts = task.execute(contexts, task.context_features(contexts) @ W0.T)
    # the mean movement goes from the start to (nearly) the neutral posture, smoothly
    torch.testing.assert_close(rollouts.paths[:, -1], task.neutral_posture.expand(20, 5), atol=0.01, rtol=0)
    steps = (rollouts.paths[:, 1:] - rollouts.paths[:, :-1]).abs()
    assert steps.max() < 0.05
    # and misses the via points by a lot
    assert rollouts.outcomes[:, :2].norm(dim=-1).min() > 0.5


def test_direct_optimum_closes_the_gap(task, generator):
    contexts = task.sample_contexts(16, generator=generator)
    optimum = optimise_policy_mean(task, contexts, max_iter=60)
    assert optimum.weights.shape == (30, 3)
    assert optimum.initial_mean_reward < -5
    assert optimum.mean_reward > -1.0
    # and generalises to fresh via points: the linear-in-context mean is a policy, not a lookup
    fresh = task.sample_contexts(50, generator=generator)
    rollouts = task.execute(fresh, task.context_features(fresh) @ optimum.weights.T)
    assert float(task.true_reward(rollouts).mean()) > -1.5
    assert rollouts.outcomes[:, :2].norm(dim=-1).median() < 0.3


def test_float32_follows(generator):
    task = ViaPointTask(dtype=torch.float32)
    W0, _ = task.initial_policy()
    assert W0.dtype == torch.float32
    contexts = task.sample_contexts(3, generator=generator)
    rollouts = task.execute(contexts, task.context_features(contexts) @ W0.T)
    assert rollouts.outcomes.dtype == torch.float32
    reference = ViaPointTask()
    expected = reference.execute(contexts.double(), reference.context_features(contexts.double()) @ W0.double().T)
    torch.testing.assert_close(rollouts.outcomes.double(), expected.outcomes, atol=1e-3, rtol=1e-4)


def test_plot_and_render(task, generator):
    import matplotlib.pyplot as plt

    W0, _ = task.initial_policy()
    contexts = task.sample_contexts(4, generator=generator)
    rollouts = task.execute(contexts, task.context_features(contexts) @ W0.T)
    fig = task.plot(rollouts)
    ax = fig.axes[0]
    from matplotlib.collections import LineCollection

    (paths,) = [c for c in ax.collections if isinstance(c, LineCollection)]
    ends = task.arm.joint_positions(rollouts.paths.to(task.dtype))[:, :, -1]  # n x T x 2
    assert len(paths.get_segments()) == 4  # one end-effector path per rollout, each as executed
    for drawn, path in zip(paths.get_segments(), ends, strict=True):
        np.testing.assert_allclose(drawn, path.numpy(), atol=1e-6)
    fig2, ax2 = plt.subplots()
    assert task.plot(rollouts, ax=ax2) is fig2
    plt.close("all")
    frames = task.render(rollouts, 1, width=48, height=32, every=25)
    assert frames.shape == (5, 32, 48, 3) and frames.dtype == np.uint8
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).sum() > 0


def test_bad_inputs(task):
    with pytest.raises(ValueError, match="contexts must have shape n x 2"):
        task.execute(torch.zeros(2, 3).double(), torch.zeros(2, 30).double())
    with pytest.raises(ValueError, match="parameters must have shape n x 30"):
        task.execute(torch.zeros(2, 2).double(), torch.zeros(2, 29).double())
    with pytest.raises(ValueError, match="same length"):
        task.execute(torch.zeros(3, 2).double(), torch.zeros(2, 30).double())
    with pytest.raises(ValueError, match="parameters must be finite"):
        task.execute(torch.zeros(1, 2).double(), torch.full((1, 30), float("nan")).double())
    with pytest.raises(ValueError, match="outcomes must have shape"):
        task.reward_of_outcomes(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="via_box"):
        ViaPointTask(via_box=((0.0, 4.0), (2.0, 5.0)))
    with pytest.raises(ValueError, match="via_time"):
        ViaPointTask(via_time=0.505)
    with pytest.raises(ValueError, match="start_posture"):
        ViaPointTask(start_posture=(0.0, 0.0))
    with pytest.raises(ValueError, match="paths"):
        task.plot(Rollouts(torch.zeros(1, 2), torch.zeros(1, 30), torch.zeros(1, 5)))

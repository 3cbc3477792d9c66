import math

import matplotlib
import mujoco
import numpy as np
import pytest
import torch

from rewardgp.raters.expert import ProgrammedExpert
from rewardgp.tasks.base import Rollouts
from rewardgp.tasks.pendulum import PendulumTask

matplotlib.use("Agg")


@pytest.fixture(scope="module")
def task() -> PendulumTask:
    return PendulumTask()


def test_small_swings_have_the_pendulum_period(task):
    rollouts = task.execute(torch.tensor([[0.1]], dtype=torch.float64), torch.zeros(1, task.basis).double())
    q = rollouts.paths[0, :, 0].numpy()
    crossings = np.flatnonzero(np.diff(np.sign(q)) != 0) * task.timestep
    half_period = math.pi * math.sqrt(task.length / 9.81)  # point mass, small angles
    assert np.diff(crossings) == pytest.approx(half_period, abs=1.5 * task.timestep)
    assert np.abs(q).max() <= 0.1 + 1e-9  # damping only takes energy away


def test_the_motor_cannot_lift_it_directly_but_pumping_swings_it_up(task):
    assert task.max_torque < task.mass * 9.81 * task.length
    full = task.execute(torch.zeros(1, 1).double(), torch.ones(1, task.basis).double())
    # from rest, a constant torque u turns back where its work has all gone into height:
    # u * a = mgl * (1 - cos a) (a little lower with damping), far below upright
    ratio = task.max_torque / (task.mass * 9.81 * task.length)
    lo, hi = 0.1, math.pi
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if ratio * mid > 1 - math.cos(mid) else (lo, mid)
    assert lo - 0.05 < float(full.outcomes[0, 0]) <= lo + 1e-3 < math.pi / 2
    assert float(full.outcomes[0, 1]) == 0.0
    # torque along the velocity (energy pumping, stepped by hand) gets it upright in time
    model, data = task.model, mujoco.MjData(task.model)
    data.qpos[0] = 0.1
    highest = 0.0
    for _ in range(task.steps):
        data.ctrl[0] = task.max_torque * (1.0 if data.qvel[0] >= 0 else -1.0)
        mujoco.mj_step(model, data)
        highest = max(highest, abs(math.remainder(data.qpos[0], 2 * math.pi)))
    assert highest > math.pi - task.upright_tolerance


def test_simulation_is_deterministic(task, generator):
    contexts = task.sample_contexts(8, generator=generator)
    params = 1.5 * torch.randn(8, task.basis, generator=generator, dtype=torch.float64)
    first, again = task.execute(contexts, params), task.execute(contexts, params)
    other = PendulumTask(threads=2).execute(contexts, params)
    for r in (again, other):
        assert torch.equal(first.outcomes, r.outcomes) and torch.equal(first.paths, r.paths)
    assert torch.equal(task.execute(contexts[5:6], params[5:6]).paths[0], first.paths[5])


def test_torques_and_outcomes_against_a_plain_computation(task, generator):
    contexts = task.sample_contexts(4, generator=generator)
    params = 2.0 * torch.randn(4, task.basis, generator=generator, dtype=torch.float64)
    rollouts = task.execute(contexts, params)
    # the primitive: normalised Gaussians, centres evenly over [0, T], width = spacing
    t = np.arange(task.steps) * task.timestep
    centres = np.linspace(0, task.duration, task.basis)
    psi = np.exp(-0.5 * ((t[:, None] - centres) / (centres[1] - centres[0])) ** 2)
    u = np.clip(task.max_torque * params.numpy() @ (psi / psi.sum(1, keepdims=True)).T, -2.5, 2.5)
    np.testing.assert_allclose(rollouts.paths[:, :-1, 2].numpy(), u, rtol=1e-12, atol=1e-12)
    q = rollouts.paths[..., 0].numpy()
    for i in range(4):
        from_hanging = np.abs([math.remainder(a, 2 * math.pi) for a in q[i]])
        highest, upright, effort = rollouts.outcomes[i].tolist()
        assert highest == pytest.approx(from_hanging.max(), abs=1e-12)
        near = math.pi - from_hanging[1:] < task.upright_tolerance
        assert upright == pytest.approx(near.sum() * task.timestep, abs=1e-12)
        assert effort == pytest.approx((u[i] ** 2).sum() * task.timestep / (2.5**2 * task.duration), rel=1e-12)


def test_true_reward_and_expert(task):
    outcomes = torch.tensor([[0.0, 0.0, 0.0], [math.pi, 0.25, 0.5], [math.pi, 2.0, 1.0]], dtype=torch.float64)
    expected = torch.tensor([0.0, 10 * (0.4 + 0.6 * 0.5) - 2 * 0.5, 10 - 2.0], dtype=torch.float64)
    torch.testing.assert_close(task.reward_of_outcomes(outcomes), expected)
    expert = ProgrammedExpert(task, noise_std=0.1, scale=(0, 10), generator=torch.Generator().manual_seed(0))
    hanging = task.execute(torch.zeros(20, 1).double(), torch.zeros(20, task.basis).double())
    swung_up = Rollouts(  # up for 0.3 s at a moderate effort
        contexts=torch.zeros(20, 1).double(),
        parameters=torch.zeros(20, task.basis).double(),
        outcomes=torch.tensor([[math.pi, 0.3, 0.4]]).double().expand(20, 3),
    )
    assert float(expert.rate(hanging).mean()) < 0.2
    assert float(expert.rate(swung_up).mean()) == pytest.approx(10 * (0.4 + 0.6 * 0.6) - 0.8, abs=0.1)


def test_bad_input_and_pictures(task, generator):
    with pytest.raises(ValueError, match="n x 1"):
        task.execute(torch.zeros(2, 2).double(), torch.zeros(2, task.basis).double())
    with pytest.raises(ValueError, match=f"n x {task.basis}"):
        task.execute(torch.zeros(2, 1).double(), torch.zeros(2, 3).double())
    with pytest.raises(ValueError, match="max_torque"):
        PendulumTask(max_torque=0.0)
    rollouts = task.execute(task.sample_contexts(3, generator=generator), torch.ones(3, task.basis).double())
    assert len(task.plot(rollouts).axes[0].lines) == 3
    frames = task.render(rollouts, 0, width=64, height=64, every=100)
    assert frames.shape == (5, 64, 64, 3) and frames.std() > 5
    assert not np.array_equal(frames[0], frames[2])

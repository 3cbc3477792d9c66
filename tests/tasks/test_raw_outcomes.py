"""Raw outcomes of every episodic task (issue 18, item 1) and the RawOutcomes wrapper.

Each task's raw recording is checked against what the task itself computes another way: the
via-point path against its own outcome features, the pendulum's traces against its torques,
the grasp's in-hand rotation against the rotation matrix its outcome features use, the gym
observations against the recorded path.
"""

import inspect
import math

import matplotlib
import numpy as np
import pytest
import torch

from rewardgp.experiments.active import ActiveExperiment, run
from rewardgp.tasks.base import EpisodicTask, Rollouts
from rewardgp.tasks.grasp import RAW_OUTCOME_NAMES as GRASP_RAW_NAMES
from rewardgp.tasks.grasp import GraspTask
from rewardgp.tasks.pendulum import PendulumTask
from rewardgp.tasks.raw import RAW_SAMPLES, RawOutcomes, resample
from rewardgp.tasks.via_point import ViaPointTask

matplotlib.use("Agg")


def sample(task, n, generator):
    contexts = task.sample_contexts(n, generator=generator)
    W0, Sigma0 = task.initial_policy()
    noise = torch.randn(n, task.parameter_dim, generator=generator, dtype=W0.dtype)
    return contexts, task.context_features(contexts) @ W0.T + noise @ torch.linalg.cholesky(Sigma0).T


@pytest.fixture(scope="module")
def via_point() -> ViaPointTask:
    return ViaPointTask()


# ------------------------------------------------------------------ resampling


@pytest.mark.parametrize("T, L", [(101, 33), (61, 33), (7, 32), (2, 5), (50, 50)])
def test_resampling_is_exact_on_a_path_linear_in_time(T, L):
    # the recording spans 0 .. 2 s in T samples, the resampling the same span in L
    times = torch.linspace(0.0, 2.0, T, dtype=torch.float64)
    a, b = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64), torch.tensor([1.5, 0.25, -4.0], dtype=torch.float64)
    values = torch.stack([a + b * times[:, None], 2 * a + b * times[:, None]])  # 2 x T x 3
    expected_times = 2.0 * torch.arange(L, dtype=torch.float64) / (L - 1)
    expected = torch.stack([a + b * expected_times[:, None], 2 * a + b * expected_times[:, None]])
    out = resample(values, L)
    assert out.shape == (2, L, 3)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out[:, [0, -1]], values[:, [0, -1]], rtol=0, atol=0)


def test_resampling_hits_recorded_samples_exactly_and_is_differentiable(generator):
    values = torch.randn(3, 101, 2, generator=generator, dtype=torch.float64)
    out = resample(values, 33)  # sample i at index 3.125 i: every eighth is a recorded one
    assert torch.equal(out[:, ::8], values[:, ::25])
    small = torch.randn(2, 6, 2, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: resample(v, 9), (small,))


def test_resampling_rejects_bad_input():
    with pytest.raises(ValueError, match="T >= 2"):
        resample(torch.zeros(2, 1, 3))
    with pytest.raises(ValueError, match="n x T x k"):
        resample(torch.zeros(2, 5))
    with pytest.raises(ValueError, match="samples must be an integer >= 2"):
        resample(torch.zeros(2, 5, 1), 1)


def test_the_default_number_of_samples_is_the_same_everywhere():
    from rewardgp.tasks.gym import GymTask

    tasks = (EpisodicTask, ViaPointTask, PendulumTask, GraspTask, GymTask)
    for method in (task.raw_outcomes for task in tasks):
        assert inspect.signature(method).parameters["samples"].default == RAW_SAMPLES


# ------------------------------------------------------------------ via point


def test_via_point_raw_path_passes_its_own_outcome_features(via_point, generator):
    contexts, parameters = sample(via_point, 6, generator)
    rollouts = via_point.execute(contexts, parameters)
    raw = via_point.raw_outcomes(rollouts)
    assert raw.shape == (6, RAW_SAMPLES, 2)
    assert via_point.raw_outcome_names == ("ee_x", "ee_y")
    via_sample = round(via_point.via_time / via_point.dmp.duration * (RAW_SAMPLES - 1))
    assert via_sample == 16
    torch.testing.assert_close(raw[:, via_sample], rollouts.outcomes[:, 0:2] + contexts, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(raw[:, -1], rollouts.outcomes[:, 2:4] + via_point.goal, rtol=1e-12, atol=1e-12)
    start = via_point.arm.end_effector(via_point.start_posture)
    torch.testing.assert_close(raw[:, 0], start.expand(6, 2), rtol=1e-12, atol=1e-12)


def test_via_point_raw_path_is_differentiable_in_the_parameters(via_point, generator):
    contexts, parameters = sample(via_point, 2, generator)
    parameters.requires_grad_(True)
    via_point.raw_outcomes(via_point.execute(contexts, parameters)).sum().backward()
    assert parameters.grad is not None and bool(parameters.grad.abs().sum() > 0)


def test_a_task_without_raw_outcomes_says_so(via_point):
    class NoRaw(ViaPointTask):
        raw_outcome_names = EpisodicTask.raw_outcome_names
        raw_outcomes = EpisodicTask.raw_outcomes

    with pytest.raises(NotImplementedError, match="NoRaw reports no raw outcomes"):
        RawOutcomes(NoRaw())


# ------------------------------------------------------------------ pendulum


def test_pendulum_raw_traces_are_its_angle_and_applied_torque(generator):
    task = PendulumTask()
    contexts, parameters = sample(task, 4, generator)
    rollouts = task.execute(contexts, parameters)
    raw = task.raw_outcomes(rollouts)
    assert raw.shape == (4, RAW_SAMPLES, 2)
    assert task.raw_outcome_names == ("angle", "torque")
    # 400 steps, 33 samples: sample i at step 12.5 i, every other one a recorded step
    torch.testing.assert_close(raw[:, 0, 0], contexts[:, 0], rtol=0, atol=0)
    torch.testing.assert_close(raw[:, ::2, 0], rollouts.paths[:, ::25, 0], rtol=0, atol=0)
    u = task.torques(parameters)
    held = torch.cat([u, u[:, -1:]], dim=1)  # the last step's torque held to the end
    torch.testing.assert_close(raw[:, ::2, 1], held[:, ::25], rtol=0, atol=0)
    assert bool((raw[..., 1].abs() <= task.max_torque).all())


# ------------------------------------------------------------------ grasp


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def test_grasp_raw_traces_are_the_object_in_hand_pose_contact_and_forces(generator):
    task = GraspTask("box_medium")
    contexts = task.sample_contexts(3, generator=generator)
    W0, _ = task.initial_policy()
    parameters = task.context_features(contexts) @ W0.T
    parameters[:, 2] = contexts[:, 2]  # jaws across the narrow side
    parameters[:, 3] = 0.5 * task.object.top  # low on the object
    parameters[:, 4] = 8.0  # a firm grip: these hold the object
    rollouts = task.execute(contexts, parameters)
    raw = task.raw_outcomes(rollouts)
    assert raw.shape == (3, RAW_SAMPLES, len(GRASP_RAW_NAMES))
    assert task.raw_outcome_names == GRASP_RAW_NAMES
    T = rollouts.paths.shape[1]
    # 61 recorded states, 33 samples: sample i at state 1.875 i, every eighth one a recorded state
    on_grid = raw[:, ::8].numpy()
    recorded = rollouts.paths[:, :: (T - 1) // 4].numpy()
    assert (T - 1) % 4 == 0 and on_grid.shape[1] == recorded.shape[1] == 5
    local, rot = task._hand_frame(recorded[..., :13])
    np.testing.assert_allclose(on_grid[..., 0:3], local, rtol=0, atol=1e-12)
    quaternion = on_grid[..., 3:7]
    np.testing.assert_allclose(np.linalg.norm(quaternion, axis=-1), 1.0, rtol=0, atol=1e-12)
    assert (quaternion[..., 0] >= 0).all()
    np.testing.assert_allclose(_rotation(quaternion), rot, rtol=0, atol=1e-12)
    both = (recorded[..., 13:15].min(axis=-1) > 0.1).astype(float)
    np.testing.assert_array_equal(on_grid[..., 7], both)
    np.testing.assert_allclose(on_grid[..., 8:10], recorded[..., 13:15], rtol=0, atol=0)
    # these grasps hold the object: in the hand at the end, as the contact outcome says
    assert bool((rollouts.outcomes[:, 5] > 0.9).all())
    assert bool((raw[:, -1, 7] == 1).all())


# ------------------------------------------------------------------ gymnasium


def test_gym_raw_outcomes_are_the_observation_sequence_and_the_alive_flag(generator):
    pytest.importorskip("gymnasium")
    from rewardgp.tasks.gym import GymTask

    task = GymTask("InvertedPendulum-v5", horizon=64, num_envs=1)
    try:
        contexts, parameters = sample(task, 4, generator)
        rollouts = task.execute(contexts, parameters)
        raw = task.raw_outcomes(rollouts)
        O = task.observation_dim
        assert raw.shape == (4, RAW_SAMPLES, O + 1)
        assert task.raw_outcome_names == ("obs0", "obs1", "obs2", "obs3", "alive")
        # 65 recorded steps, 33 samples: every other step exactly
        torch.testing.assert_close(raw[..., :O], rollouts.paths[:, ::2, :O], rtol=0, atol=0)
        torch.testing.assert_close(raw[..., O], rollouts.paths[:, ::2, -1], rtol=0, atol=0)
        lengths = rollouts.paths[:, :, -1].sum(dim=1)
        ended = lengths < task.horizon + 1
        assert bool(ended.any()), "random gains should end some InvertedPendulum episodes early"
        assert bool((raw[ended, -1, O] == 0).all()) and bool((raw[~ended, -1, O] == 1).all())
    finally:
        task.close()


# ------------------------------------------------------------------ the wrapper


def test_the_wrapper_reports_raw_outcomes_and_delegates_the_rest(via_point, generator):
    wrapped = RawOutcomes(via_point)
    assert (wrapped.context_dim, wrapped.parameter_dim) == (via_point.context_dim, via_point.parameter_dim)
    assert wrapped.outcome_dim == RAW_SAMPLES * 2 == len(wrapped.outcome_names)
    assert wrapped.outcome_names[:3] == ("ee_x@0", "ee_y@0", "ee_x@1")
    assert wrapped.reward_range == via_point.reward_range
    for mine, theirs in zip(wrapped.initial_policy(), via_point.initial_policy(), strict=True):
        assert torch.equal(mine, theirs)
    contexts, parameters = sample(via_point, 5, generator)
    torch.testing.assert_close(wrapped.context_features(contexts), via_point.context_features(contexts))

    plain = via_point.execute(contexts, parameters)
    rollouts = wrapped.execute(contexts, parameters)
    assert rollouts.outcomes.shape == (5, RAW_SAMPLES * 2)
    raw = via_point.raw_outcomes(plain)
    assert torch.equal(rollouts.outcomes, raw.flatten(1))
    assert torch.equal(rollouts.outcomes.reshape(5, RAW_SAMPLES, 2)[:, :, 1], raw[:, :, 1])
    assert torch.equal(wrapped.true_reward(rollouts), via_point.true_reward(plain))
    inner = wrapped.inner(rollouts)
    assert torch.equal(inner.outcomes, plain.outcomes) and torch.equal(inner.paths, plain.paths)
    # slices and concatenations of the wrapper's rollouts keep what the true reward needs
    again = Rollouts.cat([rollouts[3:], rollouts[:3]])
    torch.testing.assert_close(wrapped.true_reward(again), via_point.true_reward(plain).roll(-3))
    fig = wrapped.plot(rollouts)
    assert fig is not None
    with pytest.raises(ValueError, match="already has raw outcomes"):
        RawOutcomes(wrapped)


def test_the_wrapped_true_reward_is_as_differentiable_as_the_task(via_point, generator):
    wrapped = RawOutcomes(via_point)
    contexts, parameters = sample(via_point, 3, generator)
    grads = []
    for task in (via_point, wrapped):
        p = parameters.clone().requires_grad_(True)
        task.true_reward(task.execute(contexts, p)).sum().backward()
        grads.append(p.grad)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ the experiment


def test_outcomes_is_features_or_raw_and_features_binds_as_before():
    with pytest.raises(ValueError, match="outcomes must be one of"):
        ActiveExperiment(outcomes="pixels", run_dir="unused")
    assert "outcomes" not in ActiveExperiment(run_dir="unused").bound()
    assert ActiveExperiment(outcomes="raw", run_dir="unused").bound()["outcomes"] == "raw"


def test_a_tiny_run_with_raw_outcomes_fits_its_gp_to_the_raw_recording(tmp_path):
    config = ActiveExperiment(
        task="via_point",
        outcomes="raw",
        iterations=2,
        rollouts_per_iteration=8,
        eval_rollouts=8,
        oracle=False,
        plot_every=0,
        progress=False,
        run_dir=str(tmp_path / "raw"),
    )
    result = run(config)
    learner = result.learner
    assert isinstance(learner.task, RawOutcomes)
    assert learner.library.outcomes.shape[1] == RAW_SAMPLES * 2
    assert learner.num_queries > 0 and learner.model is not None
    assert learner.model.train_inputs[0].shape[-1] == RAW_SAMPLES * 2
    assert math.isfinite(result.summary.true_return)
    assert result.summary.experiment["outcomes"] == "raw"

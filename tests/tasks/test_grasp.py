import math

import matplotlib
import mujoco
import numpy as np
import pytest
import torch

from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.raters.expert import ProgrammedExpert
from rewardgp.tasks.grasp import OBJECTS, OUTCOME_NAMES, PATH_NAMES, GraspObject, GraspTask

matplotlib.use("Agg")


@pytest.fixture(scope="module")
def task() -> GraspTask:
    return GraspTask("box_medium")


def grasps(task: GraspTask, contexts: torch.Tensor, *, along: float = 0.0, height=None, force: float = 5.0):
    """Hand-designed grasps: jaws across the narrow side (yaw = object yaw), ``along`` m off
    the centre along the pads, at ``height`` (the object's centre by default)."""
    n = contexts.shape[0]
    yaw = contexts[:, 2]
    p = torch.zeros(n, 5, dtype=torch.float64)
    p[:, 0], p[:, 1], p[:, 2] = along * torch.cos(yaw), along * torch.sin(yaw), yaw
    p[:, 3] = task.object.height if height is None else height
    p[:, 4] = force
    return p


def test_scene_matches_the_objects():
    for name, obj in OBJECTS.items():
        task = GraspTask(name)
        model = task.model
        assert model.nq == 13 and model.nu == 5 and len(PATH_NAMES) == model.nq + 2
        body = model.body("object").id
        # MuJoCo's mass from the geom's density against the closed-form volume
        assert model.body_mass[body] == pytest.approx(obj.mass, rel=1e-9)
        # the object rests on the table: its lowest point is at z = 0
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        geom = model.geom("object").id
        lowest = data.geom_xpos[geom][2] - (obj.size[-1] if obj.shape != "cylinder" else obj.size[1])
        assert lowest == pytest.approx(0.0, abs=1e-12)
        assert obj.width < 0.12  # fits between the open jaws


def test_contexts_and_features(task, generator):
    contexts = task.sample_contexts(400, generator=generator)
    assert contexts.shape == (400, 3)
    assert (contexts[:, :2].abs() <= 0.15).all() and (contexts[:, 2].abs() <= task.yaw_range).all()
    phi = task.context_features(contexts)
    assert phi.shape == (400, 2) and (phi[:, 0] == 1).all()
    torch.testing.assert_close(phi[:, 1], contexts[:, 2] / task.yaw_range)
    W0, Sigma0 = task.initial_policy()
    assert W0.shape == (5, 2) and Sigma0.shape == (5, 5)
    assert bool((torch.linalg.eigvalsh(Sigma0) > 0).all())


def test_controls_follow_the_schedule(task):
    contexts = torch.tensor([[0.05, -0.02, 0.3]], dtype=torch.float64)
    p = torch.tensor([[0.01, 0.005, 0.2, 0.045, 4.0]], dtype=torch.float64)
    c = task.controls(contexts, p)[0]
    s, dt = task.schedule, task.timestep
    k = {name: round(t / dt) for name, t in (("close", s.approach), ("lift", s.lift_start), ("shake", s.shake_start))}
    start = max(0.045 + s.clearance, task.object.top + 0.03)
    assert c[0, 2] == pytest.approx(start) and c[k["close"], 2] == pytest.approx(0.045)
    assert c[k["shake"], 2] == pytest.approx(0.045 + s.lift_height)
    # the shake is along the pads (the gripper's x axis at yaw 0.2) and returns to the grasp point
    shake = c[k["shake"] : k["shake"] + round(s.shake / dt), :2] - np.array([0.06, -0.015])
    assert np.abs(shake[:, 0] * math.sin(0.2) - shake[:, 1] * math.cos(0.2)).max() < 1e-12
    assert np.abs(shake).max() == pytest.approx(s.shake_amplitude, rel=0.02)
    assert np.allclose(c[-1, :2], [0.06, -0.015]) and c[-1, 3] == pytest.approx(0.2)
    assert c[0, 4] == -s.open_force and c[k["lift"], 4] == pytest.approx(4.0)


def test_simulation_is_deterministic(generator):
    contexts = GraspTask("cylinder_small").sample_contexts(6, generator=generator)
    W0, Sigma0 = GraspTask("cylinder_small").initial_policy()
    noise = torch.randn(6, 5, generator=generator, dtype=torch.float64)
    a = GraspTask("cylinder_small")
    params = a.context_features(contexts) @ W0.T + noise @ torch.linalg.cholesky(Sigma0).T
    first, again = a.execute(contexts, params), a.execute(contexts, params)
    other = GraspTask("cylinder_small", threads=2).execute(contexts, params)  # a fresh model, two MjData
    for r in (again, other):
        assert torch.equal(first.outcomes, r.outcomes) and torch.equal(first.paths, r.paths)
    # one rollout alone gives the same as in the batch: the rollouts do not share state
    alone = a.execute(contexts[3:4], params[3:4])
    assert torch.equal(alone.paths[0], first.paths[3])


def test_outcomes_against_mujoco_kinematics(task, generator):
    contexts = task.sample_contexts(3, generator=generator)
    rollouts = task.execute(contexts, grasps(task, contexts, along=0.01))
    paths, s = rollouts.paths.numpy(), task.schedule
    start, shake = (round(t / task.timestep) // task.record_every for t in (s.lift_start, s.shake_start))
    model, data = task.model, mujoco.MjData(task.model)
    base, obj = model.body("base").id, model.body("object").id
    for i in range(3):
        rel_pos, rel_rot = [], []
        for q in paths[i, start:, : model.nq]:
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            R = data.xmat[base].reshape(3, 3)
            rel_pos.append(R.T @ (data.xpos[obj] - data.xpos[base]))
            rel_rot.append(R.T @ data.xmat[obj].reshape(3, 3))
        k = shake - start
        slip = max(np.linalg.norm(p - rel_pos[k]) for p in rel_pos[k:])
        tilt = max(math.acos(np.clip((np.trace(rel_rot[k].T @ r) - 1) / 2, -1, 1)) for r in rel_rot[k:])
        offset = math.hypot(rel_pos[0][0], rel_pos[0][2])
        quality = task.grasp_quality(rollouts[i])
        stable = math.exp(-slip / 0.01) * math.exp(-tilt / 0.2)
        assert float(quality["stable"]) == pytest.approx(stable, rel=1e-9)
        assert float(quality["centred"]) == pytest.approx(math.exp(-((offset / 0.02) ** 2)), rel=1e-9)
        lift = (paths[i, -1, 2] - paths[i, 0, 2]) / task.schedule.lift_height
        assert float(rollouts.outcomes[i, 0]) == pytest.approx(lift, rel=1e-12)
    assert dict(zip(OUTCOME_NAMES, rollouts.outcomes.mean(0).tolist(), strict=True))["contact"] == 1.0


def test_good_grasp_rated_higher_than_bad_ones(generator):
    for name in ("box_medium", "cylinder_large", "sphere_small"):
        task = GraspTask(name)
        contexts = task.sample_contexts(5, generator=generator)
        # noise as the default's order (7.5 % of the initial spread, about 0.25), given here
        # because measuring the spread takes 5000 rollouts
        expert = ProgrammedExpert(
            task, noise_std=0.25, scale=(0, 10), rounding=True, generator=torch.Generator().manual_seed(1)
        )
        good = task.execute(contexts, grasps(task, contexts))
        bad = {
            "too high": grasps(task, contexts, height=task.object.top + 0.015),
            "off the centre": grasps(task, contexts, along=0.045),
            "too weak": grasps(task, contexts, force=0.3),
            "crushing": grasps(task, contexts, force=task.max_force),
        }
        q_good = task.grasp_quality(good)
        assert bool((q_good["held"] > 0.9).all()) and bool((q_good["quality"] > 7.5).all())
        rated_good = expert.rate(good)
        for label, params in bad.items():
            rollouts = task.execute(contexts, params)
            assert bool((task.true_reward(rollouts) < q_good["quality"] - 0.5).all()), (name, label)
            assert float(expert.rate(rollouts).mean()) < float(rated_good.mean()) - 0.5, (name, label)


def test_a_short_learning_run_improves_the_grasp():
    task = GraspTask("box_medium")
    expert = ProgrammedExpert(task, noise_std=0.25, scale=(0, 10), generator=torch.Generator().manual_seed(0))
    learner = ActiveRewardLearner(task, expert, ActiveConfig(eval_rollouts=60), seed=0)
    before = learner.evaluate()
    for _ in range(10):
        learner.step()
    after = learner.evaluate()
    # The initial policy grasps the box's upper edge with just the force that balances its
    # weight (its mean grasp scores 0.3). The same loop rated with uniform noise instead (a
    # learner that cannot learn) ended at 0.1-3.2 on seeds 0-2; rated by the expert it ends
    # near 7.7 here with about a dozen ratings.
    assert before < 2.0
    assert after > 6.0, (before, after)
    assert learner.num_queries < 10 * 30 / 4


def test_bad_input_is_refused(task):
    with pytest.raises(ValueError, match="object must be one of"):
        GraspTask("teapot")
    with pytest.raises(ValueError, match="narrow|x axis"):
        GraspObject("box", (0.02, 0.04, 0.03))
    with pytest.raises(ValueError, match="wider"):
        GraspObject("sphere", (0.07,))
    with pytest.raises(ValueError, match="n x 3"):
        task.execute(torch.zeros(2, 2, dtype=torch.float64), torch.zeros(2, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="n x 5"):
        task.execute(torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="finite"):
        task.execute(torch.zeros(1, 3, dtype=torch.float64), torch.full((1, 5), math.nan, dtype=torch.float64))


def test_plot_and_render(task, generator):
    contexts = task.sample_contexts(2, generator=generator)
    rollouts = task.execute(contexts, grasps(task, contexts))
    fig = task.plot(rollouts)
    assert len(fig.axes[0].lines) >= 2
    frames = task.render(rollouts, 1, width=96, height=72, every=20)
    assert frames.shape == (math.ceil(rollouts.paths.shape[1] / 20), 72, 96, 3) and frames.dtype == np.uint8
    assert frames.std() > 5  # a scene, not a blank frame
    assert not np.array_equal(frames[0], frames[-1])  # the object has been lifted

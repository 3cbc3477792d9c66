import math

import mujoco
import numpy as np
import pytest
import torch

from rewardgp.tasks.arm import PlanarArm


def planar_fk(q: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Closed-form planar FK, written independently: link i points along q_1 + ... + q_i."""
    angles = torch.cumsum(q, dim=-1)
    steps = torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1) * lengths[:, None]
    zero = torch.zeros(*q.shape[:-1], 1, 2, dtype=q.dtype)
    return torch.cat([zero, torch.cumsum(steps, dim=-2)], dim=-2)


ARMS = [
    (2, 2.5),
    (3, [1.0, 2.5, 1.5]),
    (5, 1.0),
    (8, 5.0 / 8),
]


@pytest.mark.parametrize("links, lengths", ARMS)
def test_pk_forward_kinematics_equals_closed_form(links, lengths, generator):
    arm = PlanarArm(links, link_lengths=lengths)
    assert arm.link_lengths.shape == (links,)
    q = (torch.rand(7, 3, links, generator=generator, dtype=torch.float64) - 0.5) * 4 * math.pi
    positions = arm.joint_positions(q)
    assert positions.shape == (7, 3, links + 1, 2)
    expected = planar_fk(q, arm.link_lengths)
    # pytorch-kinematics parses URDF origins in float32 (exact for 1.0, 2.5, 0.625).
    torch.testing.assert_close(positions, expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(arm.end_effector(q), expected[..., -1, :], rtol=0, atol=1e-6)


def test_single_posture_and_straight_arm():
    arm = PlanarArm(5)
    assert arm.reach == 5.0
    straight = arm.end_effector(torch.zeros(5, dtype=torch.float64))
    torch.testing.assert_close(straight, torch.tensor([5.0, 0.0], dtype=torch.float64))
    folded = arm.end_effector(torch.tensor([math.pi / 2, 0, 0, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(folded, torch.tensor([0.0, 5.0], dtype=torch.float64), atol=1e-12, rtol=0)


def test_end_effector_gradient(generator):
    arm = PlanarArm(4, link_lengths=[1.0, 1.5, 1.5, 1.0])
    q = torch.randn(3, 4, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(arm.end_effector, (q,))
    # and the gradient equals the closed-form Jacobian
    jac = torch.autograd.functional.jacobian(lambda x: arm.end_effector(x).sum(0), q)  # 2 x 3 x 4
    angles = torch.cumsum(q.detach(), -1)
    lengths = arm.link_lengths
    # d x / d q_j = -sum_{i >= j} l_i sin(a_i); d y / d q_j = sum_{i >= j} l_i cos(a_i)
    sx = (lengths * torch.sin(angles)).flip(-1).cumsum(-1).flip(-1)
    cy = (lengths * torch.cos(angles)).flip(-1).cumsum(-1).flip(-1)
    torch.testing.assert_close(jac[0], -sx, atol=1e-6, rtol=0)
    torch.testing.assert_close(jac[1], cy, atol=1e-6, rtol=0)


def test_second_derivatives_with_higher_order(generator):
    arm = PlanarArm(3, link_lengths=[2.0, 1.5, 1.5])
    q = torch.randn(3, generator=generator, dtype=torch.float64)
    hessian = torch.autograd.functional.hessian(lambda x: arm.end_effector(x, higher_order=True)[0], q)
    # x = sum_i l_i cos(a_i), a_i = q_1 + ... + q_i: d2x / dq_j dq_k = -sum_{i >= max(j, k)} l_i cos(a_i)
    tail = (arm.link_lengths * torch.cos(torch.cumsum(q, 0))).flip(0).cumsum(0).flip(0)
    index = torch.maximum(torch.arange(3)[:, None], torch.arange(3)[None, :])
    torch.testing.assert_close(hessian, -tail[index], atol=1e-6, rtol=0)
    # both backward paths give the same first derivatives
    x = q.clone().requires_grad_(True)
    (g_fast,) = torch.autograd.grad(arm.end_effector(x).sum(), x)
    (g_plain,) = torch.autograd.grad(arm.end_effector(x, higher_order=True).sum(), x)
    torch.testing.assert_close(g_fast, g_plain)


def test_dtype_follows_input():
    arm = PlanarArm(3)
    q = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float32)
    out = arm.end_effector(q)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), planar_fk(q.double(), arm.link_lengths)[..., -1, :], atol=1e-5, rtol=0)


@pytest.mark.parametrize("links, lengths", ARMS)
def test_urdf_and_mjcf_describe_the_same_arm(links, lengths, generator):
    arm = PlanarArm(links, link_lengths=lengths)
    model = mujoco.MjModel.from_xml_string(arm.mjcf(markers=2))
    data = mujoco.MjData(model)
    assert model.nq == links and model.nu == links
    assert all(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE for j in range(links))
    np.testing.assert_allclose(model.jnt_axis, np.tile([0.0, 0.0, 1.0], (links, 1)))
    q = (torch.rand(5, links, generator=generator, dtype=torch.float64) - 0.5) * 2 * math.pi
    positions = arm.joint_positions(q)
    for b in range(q.shape[0]):
        data.qpos[:] = q[b].numpy()
        mujoco.mj_kinematics(model, data)
        bodies = np.stack([data.xpos[model.body(f"link_{i}").id] for i in range(1, links + 1)])
        tip = data.site_xpos[model.site("end_effector").id]
        mujoco_positions = np.concatenate([bodies, tip[None]])
        np.testing.assert_allclose(mujoco_positions[:, 2], 0.0, atol=1e-12)
        np.testing.assert_allclose(mujoco_positions[:, :2], positions[b].numpy(), atol=1e-6, rtol=0)


def test_urdf_names_joints_and_frames():
    arm = PlanarArm(3)
    urdf = arm.urdf()
    assert urdf.count('type="revolute"') == 3
    assert urdf.count('<axis xyz="0 0 1"/>') == 3
    assert arm.chain.get_joint_parameter_names() == ["joint_1", "joint_2", "joint_3"]


def test_render_frames_shape_and_content():
    arm = PlanarArm(5)
    q_path = torch.zeros(6, 5, dtype=torch.float64)
    q_path[3:, 0] = math.pi / 2  # the last three frames show the arm pointing up
    frames = arm.render(q_path, markers=torch.tensor([[1.0, 2.0], [-2.0, 3.0]]), width=64, height=48, every=2)
    assert frames.shape == (3, 48, 64, 3)
    assert frames.dtype == np.uint8
    assert np.abs(frames[0].astype(int) - frames[1].astype(int)).sum() == 0  # same posture (frames 0, 2)
    assert np.abs(frames[0].astype(int) - frames[2].astype(int)).sum() > 1000  # another posture
    # markers change the picture too
    plain = arm.render(q_path[:1], width=64, height=48)
    assert np.abs(plain[0].astype(int) - frames[0].astype(int)).sum() > 100
    # the camera can look elsewhere and zoom
    moved = arm.render(q_path[:1], width=64, height=48, centre=(2.0, 1.0), extent=4.0)
    assert np.abs(plain[0].astype(int) - moved[0].astype(int)).sum() > 1000


def test_render_full_size_default():
    arm = PlanarArm(2, link_lengths=2.5)
    frames = arm.render(torch.zeros(2, dtype=torch.float64))
    assert frames.shape == (1, 240, 320, 3)
    # a straight arm along +x: dark link pixels right of the image centre, none left of it
    dark = frames[0].astype(int).sum(-1) < 300
    assert dark[:, 170:].any()
    assert not dark[:, :150].any()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"links": 0}, "links"),
        ({"links": 3, "link_lengths": [1.0, 2.0]}, "link_lengths"),
        ({"links": 2, "link_lengths": [1.0, -2.0]}, "link_lengths"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PlanarArm(**kwargs)


def test_bad_inputs():
    arm = PlanarArm(3)
    with pytest.raises(ValueError, match="q must have shape"):
        arm.end_effector(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="markers"):
        arm.render(torch.zeros(3), markers=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="extent"):
        arm.render(torch.zeros(3), extent=0.0)
    with pytest.raises(ValueError, match="every"):
        arm.render(torch.zeros(3), every=0)
    with pytest.raises(ValueError, match="q_path must be finite"):
        arm.render(torch.tensor([0.0, float("nan"), 0.0]))

"""A planar n-link arm, described once and used twice.

:class:`PlanarArm` generates one description of a serial arm of revolute joints about the
z axis, all in the x-y plane: a URDF string, from which pytorch-kinematics builds the
chain that computes positions (the source of truth for kinematics), and an MJCF string
with the same link lengths and joints, which MuJoCo loads to simulate and render the arm.
Tests check that the two agree (MuJoCo's ``mj_kinematics`` against pytorch-kinematics).

Joint angles are relative: joint ``i`` rotates link ``i`` against link ``i - 1`` (the first
against the world x axis), so link ``i`` points along ``q_1 + ... + q_i``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import pytorch_kinematics as pk
import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite

# Colours of the markers drawn by :meth:`PlanarArm.render`, in order (RGBA).
MARKER_COLOURS = (
    (0.85, 0.15, 0.15, 1.0),
    (0.15, 0.65, 0.20, 1.0),
    (0.15, 0.35, 0.85, 1.0),
    (0.90, 0.60, 0.10, 1.0),
    (0.60, 0.20, 0.70, 1.0),
)


class PlanarArm:
    """A planar serial arm of ``links`` revolute joints about z.

    Args:
        links: Number of links (and joints), at least 1.
        link_lengths: One length for every link, or a sequence of ``links`` positive lengths (m).
        dtype: dtype of :attr:`link_lengths` and of the default :attr:`chain` (float64 by default).
        device: device of :attr:`link_lengths` and of the default :attr:`chain`.

    Attributes:
        links: Number of links.
        link_lengths: ``links`` link lengths.
        chain: The pytorch-kinematics chain built from :meth:`urdf` (frames ``base``,
            ``link_1`` ... ``link_n``, ``end_effector``; joints ``joint_1`` ... ``joint_n``).

    pytorch-kinematics parses URDF origins in float32, so lengths that float32 does not hold
    exactly (1.0 does) carry a relative error of about 1e-7 in the chain.
    """

    def __init__(
        self,
        links: int,
        *,
        link_lengths: float | Sequence[float] | Tensor = 1.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ):
        if not isinstance(links, int) or isinstance(links, bool) or links < 1:
            raise ValueError(f"links must be an integer >= 1; got {links!r}")
        lengths = torch.as_tensor(link_lengths, dtype=dtype, device=device)
        if lengths.dim() == 0:
            lengths = lengths.expand(links).clone()
        if lengths.shape != (links,):
            raise ValueError(f"link_lengths must be a number or {links} numbers; got shape {tuple(lengths.shape)}")
        if not bool(torch.isfinite(lengths).all()) or not bool((lengths > 0).all()):
            raise ValueError(f"link_lengths must be positive and finite; got {lengths.tolist()}")
        self.links = links
        self.link_lengths = lengths
        self._chains: dict[tuple[torch.dtype, torch.device], pk.chain.Chain] = {}
        self.chain = self._chain(lengths.dtype, lengths.device)
        names = [f"link_{i}" for i in range(1, links + 1)] + ["end_effector"]
        self._frame_names = names
        if self.chain.get_joint_parameter_names() != [f"joint_{i}" for i in range(1, links + 1)]:
            raise RuntimeError(f"unexpected joint order in the chain: {self.chain.get_joint_parameter_names()}")

    def __repr__(self) -> str:
        return f"PlanarArm(links={self.links}, link_lengths={self.link_lengths.tolist()})"

    @property
    def reach(self) -> float:
        """The arm's total length (m): the radius of its workspace."""
        return float(self.link_lengths.sum())

    # ----------------------------------------------------------------- descriptions

    def urdf(self) -> str:
        """The arm as a URDF string: links ``link_i`` joined by revolute z joints ``joint_i``.

        ``joint_1`` sits at the base's origin; ``joint_{i+1}`` and the fixed frame
        ``end_effector`` sit at the far end of the link before them. Joint limits are wide
        (+-4 pi) because URDF revolute joints need limits; kinematics ignores them.
        """
        lengths = self.link_lengths.tolist()
        parts = ['<?xml version="1.0"?>', f'<robot name="planar_arm_{self.links}">', '  <link name="base"/>']
        parent, offset = "base", 0.0
        for i, length in enumerate(lengths, start=1):
            parts += [
                f'  <link name="link_{i}">',
                "    <visual>",
                f'      <origin xyz="{length / 2!r} 0 0" rpy="0 1.5707963267948966 0"/>',
                f'      <geometry><cylinder radius="0.05" length="{length!r}"/></geometry>',
                "    </visual>",
                "  </link>",
                f'  <joint name="joint_{i}" type="revolute">',
                f'    <parent link="{parent}"/>',
                f'    <child link="link_{i}"/>',
                f'    <origin xyz="{offset!r} 0 0" rpy="0 0 0"/>',
                '    <axis xyz="0 0 1"/>',
                '    <limit lower="-12.566370614359172" upper="12.566370614359172" effort="100" velocity="100"/>',
                "  </joint>",
            ]
            parent, offset = f"link_{i}", length
        parts += [
            '  <link name="end_effector"/>',
            '  <joint name="end_effector_joint" type="fixed">',
            f'    <parent link="{parent}"/>',
            '    <child link="end_effector"/>',
            f'    <origin xyz="{offset!r} 0 0" rpy="0 0 0"/>',
            "  </joint>",
            "</robot>",
        ]
        return "\n".join(parts) + "\n"

    def mjcf(self, *, markers: int = 0, width: int = 640, height: int = 480) -> str:
        """The same arm as an MJCF string for MuJoCo.

        Bodies ``link_i`` carry hinge joints ``joint_i`` about z at their origin and a capsule
        along their x axis; the site ``end_effector`` sits at the tip of the last link. Gravity
        is off (the arm moves in a horizontal plane), each joint has a torque motor
        ``motor_i``, and an orthographic camera ``top`` looks down on the whole workspace.

        Args:
            markers: How many world sites ``marker_0`` ... to add (spheres drawn in
                :data:`MARKER_COLOURS`); their positions are set in the model's ``site_pos``.
            width: Offscreen buffer width the model allows for rendering (pixels).
            height: Offscreen buffer height (pixels).
        """
        if markers < 0:
            raise ValueError(f"markers must be >= 0; got {markers}")
        lengths = self.link_lengths.tolist()
        reach = sum(lengths)
        radius = 0.08 * max(lengths) ** 0.5
        extent = 2.2 * reach
        parts = [
            f'<mujoco model="planar_arm_{self.links}">',
            '  <compiler angle="radian" autolimits="true"/>',
            '  <option timestep="0.01" gravity="0 0 0"/>',
            "  <visual>",
            f'    <global offwidth="{int(width)}" offheight="{int(height)}"/>',
            '    <quality shadowsize="0"/>',
            '    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>',
            "  </visual>",
            "  <worldbody>",
            '    <light name="sun" pos="0 0 10" dir="0 0 -1" directional="true" castshadow="false"'
            ' diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>',
            f'    <geom name="floor" type="plane" size="{reach * 1.5!r} {reach * 1.5!r} 0.1" pos="0 0 -0.3"'
            ' rgba="0.85 0.85 0.82 1" contype="0" conaffinity="0"/>',
            f'    <camera name="top" pos="0 0 {reach * 3!r}" xyaxes="1 0 0 0 1 0"'
            f' projection="orthographic" fovy="{extent!r}"/>',
            f'    <geom name="base" type="cylinder" size="{2 * radius!r} 0.05" rgba="0.2 0.2 0.2 1"'
            ' contype="0" conaffinity="0"/>',
        ]
        indent = "    "
        offset = 0.0
        for i, length in enumerate(lengths, start=1):
            shade = 0.15 + 0.35 * (i - 1) / max(self.links - 1, 1)
            parts += [
                f'{indent}<body name="link_{i}" pos="{offset!r} 0 0">',
                f'{indent}  <joint name="joint_{i}" type="hinge" axis="0 0 1" pos="0 0 0" damping="0.1"/>',
                f'{indent}  <geom name="link_{i}_geom" type="capsule" fromto="0 0 0 {length!r} 0 0"'
                f' size="{radius!r}" rgba="{shade:.3f} {shade + 0.1:.3f} {shade + 0.35:.3f} 1"'
                ' contype="0" conaffinity="0" density="500"/>',
            ]
            indent += "  "
            offset = length
        parts.append(f'{indent}<site name="end_effector" pos="{offset!r} 0 0" size="{1.5 * radius!r}"/>')
        for _ in range(self.links):
            indent = indent[:-2]
            parts.append(f"{indent}</body>")
        for k in range(markers):
            r, g, b, a = MARKER_COLOURS[k % len(MARKER_COLOURS)]
            parts.append(
                f'    <site name="marker_{k}" type="sphere" pos="0 0 0.1" size="{2.5 * radius!r}"'
                f' rgba="{r} {g} {b} {a}"/>'
            )
        parts += ["  </worldbody>", "  <actuator>"]
        parts += [f'    <motor name="motor_{i}" joint="joint_{i}"/>' for i in range(1, self.links + 1)]
        parts += ["  </actuator>", "</mujoco>"]
        return "\n".join(parts) + "\n"

    def mujoco_model(self, *, markers: int = 0, width: int = 640, height: int = 480):
        """MuJoCo's model of :meth:`mjcf` (a ``mujoco.MjModel``); arguments as there."""
        import mujoco

        return mujoco.MjModel.from_xml_string(self.mjcf(markers=markers, width=width, height=height))

    # ----------------------------------------------------------------- kinematics

    def _chain(self, dtype: torch.dtype, device: torch.device) -> pk.chain.Chain:
        key = (dtype, torch.device(device))
        if key not in self._chains:
            self._chains[key] = pk.build_chain_from_urdf(self.urdf()).to(dtype=dtype, device=device)
        return self._chains[key]

    def joint_positions(self, q: Tensor, *, higher_order: bool = False) -> Tensor:
        """Planar positions of the base, the joints and the end effector, by pytorch-kinematics.

        Args:
            q: ``... x links`` joint angles (rad).
            higher_order: Differentiate by plain autograd through pytorch-kinematics' forward
                pass, so that second derivatives (``create_graph=True``, Hessians) work; by
                default its analytical first-order backward is used, which is faster but
                cannot be differentiated again.

        Returns:
            ``... x (links + 1) x 2``: row 0 is the base (joint 1), row ``i`` the far end of
            link ``i`` (joint ``i + 1``), the last row the end effector. Differentiable in
            ``q`` by plain autograd (pytorch-kinematics' chains do not work under ``torch.func``).
        """
        q = self._check_q(q)
        batch = q.shape[:-1]
        chain = self._chain(q.dtype, q.device)
        flat = q.reshape(-1, self.links)
        if flat.shape[0] == 0:
            return q.new_zeros(*batch, self.links + 1, 2)
        transforms = chain.forward_kinematics_tensor(flat, analytical_grad=not higher_order)  # frames x B x 4 x 4
        index = torch.as_tensor(chain.get_frame_indices(*self._frame_names), device=q.device)
        xy = transforms[index, :, :2, 3]  # (links + 1) x B x 2
        return xy.transpose(0, 1).reshape(*batch, self.links + 1, 2)

    def end_effector(self, q: Tensor, *, higher_order: bool = False) -> Tensor:
        """The end effector's planar position, by pytorch-kinematics.

        Args:
            q: ``... x links`` joint angles (rad).
            higher_order: As in :meth:`joint_positions`.

        Returns:
            ``... x 2`` positions (m), differentiable in ``q`` by plain autograd.
        """
        return self.joint_positions(q, higher_order=higher_order)[..., -1, :]

    def _check_q(self, q: Tensor) -> Tensor:
        if not isinstance(q, Tensor):
            q = as_tensor("q", q, dtype=self.link_lengths.dtype, device=self.link_lengths.device)
        elif not q.is_floating_point():
            q = q.to(self.link_lengths.dtype)
        if q.dim() < 1 or q.shape[-1] != self.links:
            raise ValueError(f"q must have shape ... x {self.links}; got {tuple(q.shape)}")
        return q

    # ----------------------------------------------------------------- rendering

    def render(
        self,
        q_path: Tensor,
        *,
        markers: Tensor | None = None,
        width: int = 320,
        height: int = 240,
        every: int = 1,
        centre: Sequence[float] | None = None,
        extent: float | None = None,
    ) -> np.ndarray:
        """Render a joint-space path with MuJoCo offscreen, seen from above.

        Uses ``MUJOCO_GL=egl`` unless another backend is set; shadows are off.

        Args:
            q_path: ``T x links`` joint angles (or ``links`` for one posture).
            markers: ``k x 2`` planar positions drawn as coloured spheres
                (:data:`MARKER_COLOURS` in order: e.g. via point red, goal green).
            width: Frame width (pixels).
            height: Frame height (pixels).
            every: Render every ``every``-th posture of the path.
            centre: The planar point the camera looks at; the base by default.
            extent: The height of the view (m); the workspace's diameter plus 10 % by default.

        Returns:
            ``frames x height x width x 3`` uint8 RGB frames, ``frames = ceil(T / every)``.
        """
        os.environ.setdefault("MUJOCO_GL", "egl")
        from rewardgp.tasks._render import render_positions

        q_path = self._check_q(q_path)
        if q_path.dim() == 1:
            q_path = q_path.unsqueeze(0)
        if q_path.dim() != 2:
            raise ValueError(f"q_path must have shape T x {self.links}; got {tuple(q_path.shape)}")
        check_finite("q_path", q_path)
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an integer >= 1; got {every!r}")
        if width < 1 or height < 1:
            raise ValueError(f"width and height must be positive; got {width} x {height}")
        k = 0
        if markers is not None:
            markers = as_tensor("markers", markers, ndim=2)
            if markers.shape[1] != 2:
                raise ValueError(f"markers must have shape k x 2; got {tuple(markers.shape)}")
            check_finite("markers", markers)
            k = markers.shape[0]
        if extent is not None and not extent > 0:
            raise ValueError(f"extent must be positive; got {extent}")
        model = self.mujoco_model(markers=k, width=max(width, 640), height=max(height, 480))
        camera = model.camera("top").id
        if centre is not None:
            model.cam_pos[camera, :2] = [float(c) for c in centre]
        if extent is not None:
            model.cam_fovy[camera] = float(extent)
        for i in range(k):
            model.site_pos[model.site(f"marker_{i}").id, :2] = markers[i].detach().cpu().double().numpy()
        path = q_path.detach().cpu().double().numpy()[::every]
        return render_positions(model, path, camera="top", width=width, height=height)

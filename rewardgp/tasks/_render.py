"""Offscreen MuJoCo frames of a recorded motion, shared by the tasks that render rollouts."""

from __future__ import annotations

import mujoco
import numpy as np


def render_positions(
    model: mujoco.MjModel, positions: np.ndarray, *, camera: str, width: int, height: int
) -> np.ndarray:
    """Replay joint positions through ``mj_forward`` and render each from ``camera``.

    Shadows are off (software rendering under ``MUJOCO_GL=egl`` is about twice as fast).

    Args:
        model: The scene; its offscreen buffer must hold ``width x height``.
        positions: ``frames x k`` joint positions, the first ``k <= nq`` entries of ``qpos``.
        camera: A camera of the scene.
        width: Frame width (pixels).
        height: Frame height (pixels).

    Returns:
        ``frames x height x width x 3`` uint8 RGB frames.
    """
    data = mujoco.MjData(model)
    k = positions.shape[1]
    frames = np.empty((positions.shape[0], height, width, 3), dtype=np.uint8)
    renderer = mujoco.Renderer(model, height=height, width=width)
    try:
        for t, q in enumerate(positions):
            data.qpos[:k] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            frames[t] = renderer.render()
    finally:
        renderer.close()
    return frames

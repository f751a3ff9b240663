"""The ground-truth simulator state a MuJoCo env outputs under ``"sim"`` (``sim_state=True``).

One layout for every MuJoCo env: ``body_xpos [nbody, 3]``, ``body_xquat [nbody, 4]`` (w, x, y, z),
``qpos``, ``qvel``, the camera's ``cam_intrinsics [3, 3]`` (pixels) and ``cam_extrinsics [4, 4]``
(world-to-camera, OpenCV axes, consistent with the possibly rotated image), enough to project
points into ``"pixels"``, and ``physics_state`` (float64,
:func:`~jopat_rl.tracks.sim_ground_truth.get_physics_state`), enough to replay the step exactly.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded

__all__ = ["SIM_STATE", "sim_state_spec", "read_sim_state"]

SIM_STATE = "sim"


def sim_state_spec(model, device) -> Composite:
    """The spec of :func:`read_sim_state` for ``model`` (a ``mujoco.MjModel``)."""
    from jopat_rl.tracks.sim_ground_truth import physics_state_size

    f32 = dict(dtype=torch.float32, device=device)
    return Composite(
        body_xpos=Unbounded(shape=(model.nbody, 3), **f32),
        body_xquat=Unbounded(shape=(model.nbody, 4), **f32),
        qpos=Unbounded(shape=(model.nq,), **f32),
        qvel=Unbounded(shape=(model.nv,), **f32),
        cam_intrinsics=Unbounded(shape=(3, 3), **f32),
        cam_extrinsics=Unbounded(shape=(4, 4), **f32),
        physics_state=Unbounded(shape=(physics_state_size(model),), dtype=torch.float64, device=device),
        device=device,
    )


def read_sim_state(model, data, camera, height: int, width: int, rotate_180: bool, device) -> TensorDict:
    """The current ``"sim"`` entry of ``model``/``data`` seen through ``camera`` at ``height x width``.

    The camera model is the ground-truth tracker's (:class:`~jopat_rl.tracks.sim_ground_truth.PinholeCamera`),
    so the env's intrinsics/extrinsics and its tracks cannot disagree."""
    from jopat_rl.tracks.sim_ground_truth import PinholeCamera, camera_id, get_physics_state

    cam = PinholeCamera.from_mujoco(model, data, camera_id(model, camera), width, height, rotate_180)

    f = dict(dtype=torch.float32, device=device)
    return TensorDict(
        body_xpos=torch.as_tensor(data.xpos.copy(), **f),
        body_xquat=torch.as_tensor(data.xquat.copy(), **f),
        qpos=torch.as_tensor(data.qpos.copy(), **f),
        qvel=torch.as_tensor(data.qvel.copy(), **f),
        cam_intrinsics=torch.as_tensor(cam.intrinsics(), **f),
        cam_extrinsics=torch.as_tensor(cam.extrinsics(), **f),
        physics_state=torch.as_tensor(get_physics_state(model, data), dtype=torch.float64, device=device),
        batch_size=[], device=device,
    )

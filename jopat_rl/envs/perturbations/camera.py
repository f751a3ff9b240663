"""Camera pose jitter at every reset, around the nominal pose of the env's model."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from jopat_rl.envs.perturbations.base import Perturbation, _mw

__all__ = ["CameraJitter", "CameraJitterState"]


@dataclass
class CameraJitterState:
    """One env's runtime state: the nominal camera pose, captured from ``model`` at its first reset
    (captured again if the env's model is replaced)."""

    model: Any = None
    pos: np.ndarray | None = None
    quat: np.ndarray | None = None


@dataclass
class CameraJitter(Perturbation):
    """Perturb the env's camera pose at every reset: position +-``pos`` m per axis and a rotation
    of up to ``rot_deg`` degrees about a random axis (camera frame). Intrinsics are unchanged.
    ``camera=None``: the env's camera."""

    name: str = "camera_jitter"
    pos: float = 0.03
    rot_deg: float = 3.0
    camera: str | None = None

    def start(self, env) -> CameraJitterState:
        return CameraJitterState()

    def after_reset(self, env, rng, state: CameraJitterState):
        m = _mw(env).model
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, self.camera or getattr(env, "camera", "corner"))
        if state.model is not m:
            state.model, state.pos, state.quat = m, m.cam_pos[cam].copy(), m.cam_quat[cam].copy()
        m.cam_pos[cam] = state.pos + rng.uniform(-self.pos, self.pos, 3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        dq = np.zeros(4)
        mujoco.mju_axisAngle2Quat(dq, axis, np.deg2rad(rng.uniform(-self.rot_deg, self.rot_deg)))
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, state.quat, dq)
        m.cam_quat[cam] = q

"""Static, visual-only bodies added to the model: an occluder in front of the target, or a
distractor on the table next to it."""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from jopat_rl.envs.perturbations.base import Perturbation, _mw

__all__ = ["InsertBody"]


def _target_position(env, target: str) -> np.ndarray:
    raw = _mw(env)
    if target == "auto":
        target = "goal" if raw.__class__.__name__.lower().startswith("sawyerreach") else "object"
    if target == "object":
        return np.asarray(raw._get_pos_objects(), np.float64)[:3].copy()
    if target == "goal":
        return np.asarray(raw._target_pos, np.float64)[:3].copy()
    return raw.data.body(target).xpos.copy()  # a body name


@dataclass
class InsertBody(Perturbation):
    """A static, visual-only body added to the model (``contype = conaffinity = 0``: no contacts).

    ``kind="occluder"``: placed on the segment from the target to the camera, ``fraction`` of the
    way towards the camera, plus a lateral offset ``U(-lateral, lateral)`` m, at every reset, so it
    hides the target (wholly or partly) from that camera. ``kind="distractor"``: placed on the
    table ``U(radius)`` m from the target at a random angle, resting at the target's height.
    ``target``: ``"object"`` (Meta-World's ``_get_pos_objects()``), ``"goal"``, ``"auto"`` (goal for
    reach, object otherwise) or a body name. ``rgba=None`` draws a colour per reset.
    ``body_name`` defaults to ``"jopat_<name>"``. No runtime state: the body is looked up by name
    in the env's model.
    """

    name: str = "occluder"
    kind: str = "occluder"
    shape: str = "box"
    size: tuple[float, ...] = (0.035, 0.035, 0.035)
    rgba: tuple[float, float, float, float] | None = (0.55, 0.35, 0.2, 1.0)
    target: str = "auto"
    fraction: float = 0.25
    lateral: float = 0.01
    radius: tuple[float, float] = (0.08, 0.15)
    body_name: str = ""

    def __post_init__(self):
        if self.kind not in ("occluder", "distractor"):
            raise ValueError(f"kind must be 'occluder' or 'distractor', got {self.kind!r}")
        if not self.body_name:
            self.body_name = f"jopat_{self.name}"

    def edit_spec(self, spec, env):
        body = spec.worldbody.add_body(name=self.body_name, pos=[0.0, 0.0, -5.0])
        gtype = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
                 "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE}[self.shape]
        size = list(self.size) + [0.0] * (3 - len(self.size))
        body.add_geom(name=self.body_name + "_geom", type=gtype, size=size,
                      rgba=list(self.rgba or (0.5, 0.5, 0.5, 1.0)), contype=0, conaffinity=0, mass=0.0)

    def body_id(self, env) -> int:
        raw = _mw(env)
        return mujoco.mj_name2id(raw.model, mujoco.mjtObj.mjOBJ_BODY, self.body_name)

    def after_reset(self, env, rng, state):
        raw = _mw(env)
        m, d = raw.model, raw.data
        mujoco.mj_forward(m, d)
        bid = self.body_id(env)
        target = _target_position(env, self.target)
        if self.kind == "occluder":
            cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, getattr(env, "camera", "corner"))
            cam_pos = d.cam_xpos[cam].copy()
            ray = cam_pos - target
            pos = target + self.fraction * ray
            side = np.cross(ray, [0.0, 0.0, 1.0])
            side /= max(np.linalg.norm(side), 1e-9)
            pos = pos + rng.uniform(-self.lateral, self.lateral) * side
        else:
            r = rng.uniform(*self.radius)
            a = rng.uniform(0, 2 * np.pi)
            pos = target + np.array([r * np.cos(a), r * np.sin(a), 0.0])
            pos[2] = max(target[2], self.size[-1] if self.shape == "box" else self.size[0])
        m.body_pos[bid] = pos
        if self.rgba is None:
            gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, self.body_name + "_geom")
            m.geom_rgba[gid] = np.r_[rng.uniform(0.05, 0.95, 3), 1.0]

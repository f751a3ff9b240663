"""Out-of-distribution perturbations for the Meta-World env: composable, seeded, simulator-level.

Each perturbation is a small object with up to four hooks that :class:`~jopat_rl.envs.MetaWorldEnv`
calls (``make_metaworld_env(..., perturbations=[...])``):

* ``edit_spec(spec, env)``   - edit the MuJoCo model (``mujoco.MjSpec``) **before** the simulation
  is built; the env recompiles the model once, at construction;
* ``before_reset(env, rng)`` - after the layout is chosen, before ``reset`` (e.g. the object range);
* ``after_reset(env, rng)``  - after ``reset`` (camera, lights, colours, body placement);
* ``before_step(env, rng)``  - before every ``step`` (fault injection).

Every perturbation draws only from its own ``numpy`` generator, seeded from the env seed and the
perturbation's position in the list (:class:`PerturbationSet`), so the same seed gives the same
perturbed episodes, and adding a perturbation does not change the draws of the others.
Nothing here changes the dynamics of the task objects except :class:`WidenInitRange` (which
moves where they start) and :class:`SimFault` (which breaks the simulation on purpose).

Ground truth stays ground truth: the perturbations edit the very ``MjModel``/``MjData`` that is
rendered, so :class:`~jopat_rl.tracks.sim_ground_truth.SimGroundTruthTracker` (built on
``env.mj_model``) and the ``("sim", "cam_extrinsics")`` output see the jittered camera, and the
inserted bodies appear in its depth and segmentation renders (points behind an occluder become
invisible). ``tests/test_perturbations.py`` checks both.

Catalogue (the names are accepted by :func:`make_perturbation` / :func:`parse_perturbations`):

=====================  =============================================================================
``widen_init``         :class:`WidenInitRange`: object start xy = layout's + U(-margin, margin)
                       (``margin=0.05`` m: the initial-position range grows by 5 cm per side)
``occluder``           :class:`InsertBody` ``kind="occluder"``: a visual-only box on the
                       camera-target ray, ``fraction`` of the way from the target to the camera
``distractor``         :class:`InsertBody` ``kind="distractor"``: a visual-only object on the table
                       8-15 cm from the target, random colour
``camera_jitter``      :class:`CameraJitter`: camera position +-``pos`` m, rotation +-``rot_deg``
``lighting``           :class:`Lighting`: light intensities x U(lo, hi), light positions jittered
``recolour``           :class:`Recolour`: materials / static geoms tinted, textures swapped
``fault``              :class:`SimFault`: raise, or NaN the state, at step ``at_step`` (tests)
=====================  =============================================================================

Example:
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
    'egl'
    >>> from jopat_rl.envs import make_metaworld_env
    >>> env = make_metaworld_env("push-v3", seed=0, image_size=32,
    ...                          perturbations=parse_perturbations("occluder+camera_jitter"))
    >>> env.reset()["pixels"].shape
    torch.Size([3, 32, 32])
    >>> [p.name for p in env.perturbations]
    ['occluder', 'camera_jitter']
    >>> env.close()
"""
from __future__ import annotations

import copy
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import mujoco
import numpy as np

__all__ = [
    "Perturbation",
    "PerturbationSet",
    "WidenInitRange",
    "InsertBody",
    "CameraJitter",
    "Lighting",
    "Recolour",
    "SimFault",
    "InjectedSimFault",
    "PERTURBATIONS",
    "make_perturbation",
    "parse_perturbations",
    "rebuild_with_spec_edits",
]


class InjectedSimFault(RuntimeError):
    """Raised by :class:`SimFault` ``kind="raise"`` (a stand-in for a simulator crash)."""


@dataclass
class Perturbation:
    """Base class: all hooks are no-ops. ``name`` identifies the perturbation in tables."""

    name: str = "none"

    def edit_spec(self, spec: mujoco.MjSpec, env) -> None:  # noqa: D401 - hook
        """Edit the model before it is compiled (only called once, at env construction)."""

    def before_reset(self, env, rng: np.random.Generator) -> None:
        """Called after the layout is set, before the simulator reset."""

    def after_reset(self, env, rng: np.random.Generator) -> None:
        """Called after the simulator reset (``mj_forward`` follows)."""

    def before_step(self, env, rng: np.random.Generator) -> None:
        """Called before every simulator step."""

    @property
    def edits_model(self) -> bool:
        return type(self).edit_spec is not Perturbation.edit_spec

    def describe(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------------- helpers
def _mw(env):
    """The raw Meta-World env of a :class:`MetaWorldEnv` (or a raw env itself)."""
    return getattr(env, "_env", env)


def _target_position(env, target: str) -> np.ndarray:
    raw = _mw(env)
    if target == "auto":
        target = "goal" if raw.__class__.__name__.lower().startswith("sawyerreach") else "object"
    if target == "object":
        return np.asarray(raw._get_pos_objects(), np.float64)[:3].copy()
    if target == "goal":
        return np.asarray(raw._target_pos, np.float64)[:3].copy()
    return raw.data.body(target).xpos.copy()  # a body name


def rebuild_with_spec_edits(env, perturbations: Sequence[Perturbation]) -> None:
    """Recompile ``env``'s Meta-World model with the ``edit_spec`` of ``perturbations``.

    The model is re-read from its XML as an ``MjSpec``, edited, compiled, and swapped into the
    Meta-World env (``model``, ``data``); the fields Meta-World changes at construction (the
    mocap weld ``eq_data``) are copied over. Inserted bodies must be static and visual-only so
    ``qpos``/``qvel`` keep their layout (checked).
    """
    raw = _mw(env)
    old = raw.model
    spec = mujoco.MjSpec.from_file(raw.fullpath)
    for p in perturbations:
        p.edit_spec(spec, env)
    model = spec.compile()
    if (model.nq, model.nv, model.nu, model.neq) != (old.nq, old.nv, old.nu, old.neq):
        raise ValueError("perturbation model edits must not add joints, actuators or equalities "
                         f"(nq/nv/nu/neq {old.nq}/{old.nv}/{old.nu}/{old.neq} -> "
                         f"{model.nq}/{model.nv}/{model.nu}/{model.neq})")
    model.eq_data[:] = old.eq_data
    model.opt.timestep = old.opt.timestep
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, old.vis.global_.offwidth)
    model.vis.global_.offheight = max(model.vis.global_.offheight, old.vis.global_.offheight)
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = raw.data.qpos, raw.data.qvel
    mujoco.mj_forward(model, data)
    raw.model, raw.data = model, data
    renderer = getattr(raw, "mujoco_renderer", None)
    if renderer is not None:  # gymnasium's own renderer (unused by jopat-rl) must not keep the old model
        try:
            renderer.close()
        except Exception:  # noqa: BLE001
            pass
        renderer.model, renderer.data = model, data


class PerturbationSet:
    """An ordered list of perturbations with one seeded generator each (see module docstring).

    Each env works on its own (shallow) copies, so one list can be given to an env factory that
    builds many envs; ``env.perturbations.items`` are the live copies.
    """

    def __init__(self, perturbations: Sequence[Perturbation] = (), seed: int | None = 0):
        for p in perturbations:
            if not isinstance(p, Perturbation):
                raise TypeError(f"perturbations: expected Perturbation objects, got {type(p).__name__}")
        self.items = [copy.copy(p) for p in perturbations]
        self.names = [p.name for p in self.items]
        self.seed(seed)

    def __iter__(self):
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)

    def __bool__(self) -> bool:
        return bool(self.items)

    def seed(self, seed: int | None) -> None:
        base = 0 if seed is None else int(seed)
        self.rngs = [np.random.default_rng([base & 0xFFFFFFFF, i, zlib.crc32(p.name.encode())])
                     for i, p in enumerate(self.items)]

    def build(self, env) -> None:
        editing = [p for p in self.items if p.edits_model]
        if editing:
            rebuild_with_spec_edits(env, editing)

    def before_reset(self, env) -> None:
        for p, r in zip(self.items, self.rngs):
            p.before_reset(env, r)

    def after_reset(self, env) -> None:
        for p, r in zip(self.items, self.rngs):
            p.after_reset(env, r)
        if self.items:
            raw = _mw(env)
            mujoco.mj_forward(raw.model, raw.data)

    def before_step(self, env) -> None:
        for p, r in zip(self.items, self.rngs):
            p.before_step(env, r)

    def describe(self) -> list[dict]:
        return [p.describe() for p in self.items]


# ------------------------------------------------------------------------------ perturbations
@dataclass
class WidenInitRange(Perturbation):
    """Widen the objects' initial-position range by ``margin`` metres on each side.

    Meta-World fixes each layout's object (and goal) position in the task's ``rand_vec``; this
    adds ``U(-margin, margin)`` to its ``dims`` (default the object's x, y: ``rand_vec[0:2]``), so
    the start positions cover the original range grown by ``margin`` per side. Meta-World's
    ``reset_model`` of reach/push loops until object and goal are ``min_goal_distance`` apart;
    draws that violate it are redrawn (up to 50 times, then the layout is kept unchanged).
    """

    name: str = "widen_init"
    margin: float = 0.05
    dims: tuple[int, ...] = (0, 1)
    min_goal_distance: float = 0.15
    last_offset: list = field(default_factory=list, repr=False, compare=False)

    def before_reset(self, env, rng):
        raw = _mw(env)
        vec = np.asarray(raw._last_rand_vec, np.float64).copy()
        dims = [d for d in self.dims if d < len(vec)]
        for _ in range(50):
            off = rng.uniform(-self.margin, self.margin, len(dims))
            new = vec.copy()
            new[dims] += off
            if len(new) < 6 or np.linalg.norm(new[:2] - new[3:5]) >= self.min_goal_distance:
                raw._last_rand_vec = new
                self.last_offset = off.tolist()
                return
        self.last_offset = [0.0] * len(dims)

    def describe(self) -> dict:
        d = asdict(self)
        d.pop("last_offset", None)
        return d


@dataclass
class InsertBody(Perturbation):
    """A static, visual-only body added to the model (``contype = conaffinity = 0``: no contacts).

    ``kind="occluder"``: placed on the segment from the target to the camera, ``fraction`` of the
    way towards the camera, plus a lateral offset ``U(-lateral, lateral)`` m, at every reset, so it
    hides the target (wholly or partly) from that camera. ``kind="distractor"``: placed on the
    table ``U(radius)`` m from the target at a random angle, resting at the target's height.
    ``target``: ``"object"`` (Meta-World's ``_get_pos_objects()``), ``"goal"``, ``"auto"`` (goal for
    reach, object otherwise) or a body name. ``rgba=None`` draws a colour per reset.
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

    def after_reset(self, env, rng):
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


@dataclass
class CameraJitter(Perturbation):
    """Perturb the env's camera pose at every reset: position +-``pos`` m per axis and a rotation
    of up to ``rot_deg`` degrees about a random axis (camera frame). Intrinsics are unchanged."""

    name: str = "camera_jitter"
    pos: float = 0.03
    rot_deg: float = 3.0
    camera: str | None = None
    _orig: Any = field(default=None, repr=False, compare=False)

    def after_reset(self, env, rng):
        m = _mw(env).model
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, self.camera or getattr(env, "camera", "corner"))
        if self._orig is None or self._orig[0] is not m:
            self._orig = (m, m.cam_pos[cam].copy(), m.cam_quat[cam].copy())
        _, p0, q0 = self._orig
        m.cam_pos[cam] = p0 + rng.uniform(-self.pos, self.pos, 3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        dq = np.zeros(4)
        mujoco.mju_axisAngle2Quat(dq, axis, np.deg2rad(rng.uniform(-self.rot_deg, self.rot_deg)))
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, q0, dq)
        m.cam_quat[cam] = q

    def describe(self) -> dict:
        return {"name": self.name, "pos": self.pos, "rot_deg": self.rot_deg, "camera": self.camera}


@dataclass
class Lighting(Perturbation):
    """Scale every light's diffuse/specular colour (and the headlight) by ``U(lo, hi)`` and shift
    light positions by +-``pos`` m, at every reset."""

    name: str = "lighting"
    lo: float = 0.3
    hi: float = 1.6
    pos: float = 0.3
    _orig: Any = field(default=None, repr=False, compare=False)

    def after_reset(self, env, rng):
        m = _mw(env).model
        if self._orig is None or self._orig[0] is not m:
            self._orig = (m, m.light_diffuse.copy(), m.light_specular.copy(), m.light_pos.copy(),
                          np.array(m.vis.headlight.diffuse), np.array(m.vis.headlight.ambient))
        _, dif, spec, lpos, hd, ha = self._orig
        s = rng.uniform(self.lo, self.hi, (m.nlight, 1))
        m.light_diffuse[:] = np.clip(dif * s, 0, 1)
        m.light_specular[:] = np.clip(spec * s, 0, 1)
        m.light_pos[:] = lpos + rng.uniform(-self.pos, self.pos, lpos.shape)
        h = rng.uniform(self.lo, self.hi)
        m.vis.headlight.diffuse = np.clip(hd * h, 0, 1)
        m.vis.headlight.ambient = np.clip(ha * h, 0, 1)

    def describe(self) -> dict:
        return {"name": self.name, "lo": self.lo, "hi": self.hi, "pos": self.pos}


@dataclass
class Recolour(Perturbation):
    """Colour and texture shift at every reset: every material's ``rgba`` (which multiplies its
    texture) and the ``rgba`` of static geoms get a random tint of ``strength``; with
    ``swap_textures`` the materials of static (world-welded) geoms are permuted among them."""

    name: str = "recolour"
    strength: float = 0.6
    swap_textures: bool = True
    _orig: Any = field(default=None, repr=False, compare=False)

    def after_reset(self, env, rng):
        m = _mw(env).model
        if self._orig is None or self._orig[0] is not m:
            static = np.flatnonzero(m.body_weldid[m.geom_bodyid] == 0)
            self._orig = (m, m.mat_rgba.copy(), m.geom_rgba.copy(), m.geom_matid.copy(), static)
        _, mat_rgba, geom_rgba, matid, static = self._orig
        tint = 1.0 + self.strength * rng.uniform(-1, 1, (m.nmat, 3))
        m.mat_rgba[:] = mat_rgba
        m.mat_rgba[:, :3] = np.clip(mat_rgba[:, :3] * tint, 0, 1)
        m.geom_rgba[:] = geom_rgba
        gt = 1.0 + self.strength * rng.uniform(-1, 1, (len(static), 3))
        m.geom_rgba[static, :3] = np.clip(geom_rgba[static, :3] * gt, 0, 1)
        m.geom_matid[:] = matid
        if self.swap_textures:
            with_mat = static[matid[static] >= 0]
            if len(with_mat) > 1:
                m.geom_matid[with_mat] = matid[with_mat][rng.permutation(len(with_mat))]

    def describe(self) -> dict:
        return {"name": self.name, "strength": self.strength, "swap_textures": self.swap_textures}


@dataclass
class SimFault(Perturbation):
    """Break the simulation on purpose (to test fault handling): at step ``at_step`` of the
    episodes in ``episodes`` (reset counts, 0-based; ``None`` = every episode) either raise
    :class:`InjectedSimFault` (``kind="raise"``) or write NaN into ``qpos`` (``kind="nan"``;
    MuJoCo then warns ``mjWARN_BADQPOS`` and resets the state)."""

    name: str = "fault"
    kind: str = "raise"
    at_step: int = 5
    episodes: tuple[int, ...] | None = None
    _episode: int = field(default=-1, repr=False, compare=False)
    _step: int = field(default=0, repr=False, compare=False)

    def __post_init__(self):
        if self.kind not in ("raise", "nan"):
            raise ValueError(f"kind must be 'raise' or 'nan', got {self.kind!r}")

    def before_reset(self, env, rng):
        self._episode += 1
        self._step = 0

    def before_step(self, env, rng):
        self._step += 1
        if self._step != self.at_step or (self.episodes is not None and self._episode not in self.episodes):
            return
        if self.kind == "raise":
            raise InjectedSimFault(f"injected simulator fault at step {self._step} of episode {self._episode}")
        _mw(env).data.qpos[:] = np.nan

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "at_step": self.at_step, "episodes": self.episodes}


PERTURBATIONS: dict[str, Any] = {
    "widen_init": WidenInitRange,
    "occluder": lambda **kw: InsertBody(**{"name": "occluder", "kind": "occluder", **kw}),
    "distractor": lambda **kw: InsertBody(**{"name": "distractor", "kind": "distractor", "shape": "cylinder",
                                             "size": (0.025, 0.04), "rgba": None, **kw}),
    "camera_jitter": CameraJitter,
    "lighting": Lighting,
    "recolour": Recolour,
    "fault": SimFault,
}


def make_perturbation(name: str, **kwargs) -> Perturbation:
    """Build a perturbation by catalogue name (see the module docstring), e.g. ``("occluder", fraction=0.3)``."""
    if name not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {name!r}; known: {sorted(PERTURBATIONS)}")
    return PERTURBATIONS[name](**kwargs)


def parse_perturbations(spec: str | Sequence | None) -> list[Perturbation]:
    """``"occluder+camera_jitter"``, ``["lighting", {"name": "widen_init", "margin": 0.1}]``, ``None``/"none" -> list."""
    if spec is None:
        return []
    if isinstance(spec, str):
        spec = [s for s in spec.replace(",", "+").split("+") if s.strip() and s.strip() != "none"]
    out = []
    for item in spec:
        if isinstance(item, Perturbation):
            out.append(item)
        elif isinstance(item, str):
            out.append(make_perturbation(item.strip()))
        elif isinstance(item, dict):
            kw = dict(item)
            out.append(make_perturbation(kw.pop("name"), **kw))
        else:
            raise TypeError(f"perturbation spec items must be names, dicts or Perturbation objects, got {item!r}")
    return out

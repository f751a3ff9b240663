"""Exact LIBERO state replay and the MuJoCo camera behind a LIBERO env's frames, for ground-truth tracks.

:func:`replay_states` re-renders recorded simulator states (LIBERO's HDF5 ``states``) in an env of
:func:`~jopat_rl.envs.libero.make_libero_env`; :func:`libero_camera` / :func:`libero_tracker` give the camera
and the :class:`~jopat_rl.tracks.sim_ground_truth.SimGroundTruthTracker` of its frames;
:func:`libero_model_xml` / :func:`libero_reset_from_xml` carry a demo's scene (the joint-less fixtures its
flattened states lack). :mod:`jopat_rl.envs.libero` exports them too, as the LIBERO front door.
"""

from __future__ import annotations

import copy
import os

import numpy as np
import torch

__all__ = ["libero_control_env", "libero_camera", "libero_tracker", "libero_model_xml", "libero_reset_from_xml",
           "replay_states"]


def _libero_wrapper(env):
    """The torchrl ``LiberoWrapper`` under ``env`` (itself, or the base of a ``TransformedEnv``)."""
    base = getattr(env, "base_env", env)
    if not hasattr(base, "_env") or not hasattr(base, "flip_image"):
        raise TypeError(f"expected a LIBERO env (make_libero_env / torchrl LiberoEnv), got {type(base).__name__}")
    return base


def libero_control_env(env):
    """LIBERO's ``OffScreenRenderEnv`` (``sim``, ``set_init_state``, ``get_sim_state``) under ``env``."""
    return _libero_wrapper(env)._env


def libero_camera(env, camera: str | None = None) -> dict:
    """The MuJoCo camera behind ``env``'s ``"pixels"`` (or ``camera``, e.g. ``"robot0_eye_in_hand"``).

    Returns a dict: ``model``/``data`` (the raw ``mujoco.MjModel``/``MjData`` of the *current* sim:
    LIBERO rebuilds both at every reset), ``camera``, ``width``, ``height``, ``flip_x``/``flip_y`` (how
    the env's frames are flipped against MuJoCo's true render: robosuite reads pixels bottom-up, so
    ``flip_image=True`` gives a left-right mirror, ``False`` an upside-down image), ``scene_option``
    (a copy of robosuite's ``MjvOption``: collision geoms hidden) and ``intrinsics`` ``[3, 3]`` /
    ``extrinsics`` ``[4, 4]`` (world to the frames' OpenCV camera; see
    :class:`~jopat_rl.tracks.sim_ground_truth.PinholeCamera`) at the current state.
    """
    from jopat_rl.tracks.sim_ground_truth import PinholeCamera, camera_id

    base = _libero_wrapper(env)
    inner = base._env.env  # the robosuite environment
    name = base.camera if camera is None else camera
    if name not in inner.camera_names:
        raise ValueError(f"camera {name!r}: this LIBERO env renders {list(inner.camera_names)} (make_libero_env "
                         "renders only the cameras it returns: pass wrist_camera= or render_unused_cameras=True)")
    i = list(inner.camera_names).index(name)
    sim = inner.sim
    model, data = sim.model._model, sim.data._data
    w, h = int(inner.camera_widths[i]), int(inner.camera_heights[i])
    flip_x, flip_y = bool(base.flip_image), not bool(base.flip_image)
    cam = PinholeCamera.from_mujoco(model, data, camera_id(model, name), w, h, flip=(flip_x, flip_y))
    ctx = getattr(sim, "_render_context_offscreen", None)
    return {"model": model, "data": data, "camera": name, "width": w, "height": h, "flip_x": flip_x,
            "flip_y": flip_y, "scene_option": copy.deepcopy(ctx.vopt) if ctx is not None else None,
            "intrinsics": cam.intrinsics(), "extrinsics": cam.extrinsics()}


def libero_tracker(env, **kwargs):
    """The :class:`~jopat_rl.tracks.sim_ground_truth.SimGroundTruthTracker` of a LIBERO env's ``"pixels"``
    (:func:`make_libero_env`): its current MuJoCo model, camera, size, image flip and geom groups
    (:func:`libero_camera`). LIBERO rebuilds its model at every reset (``hard_reset``): build the tracker
    after the reset that precedes the replay. (Here, not in ``jopat_rl.tracks``: trackers never import envs.)"""
    from jopat_rl.tracks.sim_ground_truth import SimGroundTruthTracker

    cam = libero_camera(env)
    return SimGroundTruthTracker(cam["model"], cam["camera"], cam["width"], cam["height"], flip_x=cam["flip_x"],
                                 flip_y=cam["flip_y"], scene_option=cam["scene_option"], **kwargs)


def libero_model_xml(env) -> str:
    """The MuJoCo XML of ``env``'s current scene (``sim.model.get_xml()``, what robosuite's
    ``DataCollectionWrapper`` and LIBERO's demo files store as ``data/demo_<i>`` attribute ``model_file``).
    It holds what the flattened ``states`` lack: the poses of the joint-less fixtures (cabinets, stoves,
    ...), which each reset draws from numpy's global RNG. Read it after the reset that starts the demo."""
    return str(libero_control_env(env).env.sim.model.get_xml())


def _localize_model_xml(xml: str) -> str:
    """``xml``'s mesh and texture paths pointed at this machine's robosuite and LIBERO assets (a demo file
    written elsewhere names the writer's paths). robosuite's part is LIBERO's ``postprocess_model_xml``
    (robosuite's own ``edit_model_xml`` fails on LIBERO's asset paths); LIBERO's assets are re-rooted at
    ``get_libero_path("assets")`` by the path after their last ``assets`` folder, when that file exists."""
    import xml.etree.ElementTree as ET

    from libero.libero import get_libero_path
    from libero.libero.envs.utils import postprocess_model_xml

    xml = postprocess_model_xml(xml, {})
    assets = get_libero_path("assets")
    root = ET.fromstring(xml)
    changed = False
    asset = root.find("asset")
    for elem in (list(asset) if asset is not None else []):
        path = elem.get("file")
        if not path or os.path.exists(path) or "assets" not in path.split("/"):
            continue
        parts = path.split("/")
        tail = parts[max(i for i, p in enumerate(parts) if p == "assets") + 1:]
        local = os.path.join(assets, *tail)
        if os.path.exists(local):
            elem.set("file", local)
            changed = True
    return ET.tostring(root, encoding="utf8").decode("utf8") if changed else xml


def libero_reset_from_xml(env, model_xml: str) -> None:
    """Rebuild ``env``'s scene from a demo's ``model_file`` XML (:func:`libero_model_xml`), as robosuite's
    ``playback_demonstrations_from_hdf5.py`` and LIBERO's ``create_dataset.py`` do before setting the
    demo's states: ``reset_from_xml_string`` (a deterministic reset: no fixture or object placement is
    drawn) then ``sim.reset()``. The fixtures then stand where they stood when the demo was recorded,
    whatever seed the env was reset with. LIBERO rebuilds the MuJoCo model here: build trackers after it.
    Set a state (:func:`replay_states`) before reading frames; reset the env before stepping on."""
    inner = libero_control_env(env).env
    inner.reset_from_xml_string(_localize_model_xml(model_xml))
    inner.sim.reset()


def replay_states(env, states, *, wrist: bool = False, observe=None, model_xml: str | None = None) -> dict:
    """Re-render recorded LIBERO simulator states (``[T, D]``: ``sim.get_state().flatten()``, as in
    LIBERO's HDF5 ``states``) in ``env``, in the env's own (upright) image convention.

    Each state goes through LIBERO's ``set_init_state`` (``set_state_from_flattened``, ``forward``,
    observables refreshed), so frames are exactly what the env's renderer shows at that state.
    Returns ``{"pixels": uint8 [T, 3, H, W]}`` plus ``"wrist_pixels"`` (``wrist=True``; needs the env's
    ``wrist_camera``) and ``"frames"`` (``observe(mj_data)`` per state, e.g.
    :meth:`~jopat_rl.tracks.sim_ground_truth.SimGroundTruthTracker.observe`). The env is left at the last
    state; reset it before stepping on. ``D`` must match the env's model (same task and robosuite).

    ``model_xml``: the demo's ``model_file`` (:func:`libero_model_xml`); the scene is first rebuilt from it
    (:func:`libero_reset_from_xml`), so the joint-less fixtures stand where the demo had them and the
    frames are the recorded ones; without it they stand where the env's last reset put them (numpy's
    global RNG), which the flattened states cannot undo (``tests/test_libero_hdf5.py``). ``observe`` must
    then be bound to the rebuilt model: build the tracker after :func:`libero_reset_from_xml` instead.
    """
    base = _libero_wrapper(env)
    ctrl = base._env
    if model_xml is not None:
        if observe is not None:
            raise ValueError("replay_states(model_xml=..., observe=...): the tracker would watch the model the XML "
                             "reset replaces; call libero_reset_from_xml(env, xml), build the tracker, then replay")
        libero_reset_from_xml(env, model_xml)
    states = np.asarray(states, np.float64)
    sim = ctrl.sim
    want = 1 + sim.model.nq + sim.model.nv  # time, qpos, qvel
    if states.ndim != 2 or states.shape[1] != want:
        raise ValueError(f"states: expected shape [T, {want}] (time, qpos, qvel) for this LIBERO task, "
                         f"got {list(states.shape)}")
    if wrist and base.wrist_camera is None:
        raise ValueError("replay_states(wrist=True): build the env with wrist_camera='robot0_eye_in_hand'")
    pixels, wrists, frames = [], [], []
    for state in states:
        obs = ctrl.set_init_state(state)
        pixels.append(base._read_image(obs[f"{base.camera}_image"]))
        if wrist:
            wrists.append(base._read_image(obs[f"{base.wrist_camera}_image"]))
        if observe is not None:
            frames.append(observe(ctrl.sim.data._data))
    out = {"pixels": torch.stack(pixels)}
    if wrist:
        out["wrist_pixels"] = torch.stack(wrists)
    if observe is not None:
        out["frames"] = frames
    return out

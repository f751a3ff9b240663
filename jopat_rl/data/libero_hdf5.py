"""LIBERO's original demonstrations: robomimic-layout HDF5 files, read, written and replayed.

The layout (LIBERO's ``scripts/create_dataset.py``, read by ``libero.libero.utils.dataset_utils``)::

    data                      attrs: env_args (JSON), problem_info (JSON), bddl_file_content, ...
    data/demo_<i>/actions     float [T, 7]   (OSC delta pose + gripper)
    data/demo_<i>/states      float [T, D]   (MuJoCo time, qpos, qvel: sim.get_state().flatten())
    data/demo_<i>/obs/agentview_rgb, obs/eye_in_hand_rgb   uint8 [T, H, W, 3]
    data/demo_<i>/obs/ee_states [T, 6] (eef position, axis-angle), obs/gripper_states [T, 2], obs/joint_states
    data/demo_<i>/robot_states  float [T, 9]   (gripper qpos, eef position, eef quaternion xyzw), when present
    data/demo_<i>             attrs: num_samples, model_file (the scene's MuJoCo XML, robosuite's ``model.xml``)

``model_file`` matters for replay: LIBERO's fixtures (cabinets, stoves, ...) have no joints, so their
poses, drawn at each reset from numpy's global RNG, are in the scene XML and not in ``states``; the
replay rebuilds the scene from it (:func:`~jopat_rl.envs.libero.libero_reset_from_xml`), as robosuite's
``playback_demonstrations_from_hdf5.py`` does, and the frames are then the demo's whatever the env's seed.

Proprioception (``state=True``) comes out in the layout of the env's ``state``
(torchrl's ``LiberoEnv`` default ``proprio_keys``: eef position, eef quaternion xyzw, gripper qpos; 9-d), so a
model trained on these files reads the same vector in :func:`~jopat_rl.envs.libero.make_libero_env`: from
``robot_states`` reordered, else from ``obs/ee_states`` (axis-angle back to the quaternion) and
``obs/gripper_states``.

Images are stored as robosuite renders them (OpenGL, bottom row first); :class:`LiberoHDF5Source`
turns them into the env's upright convention (:func:`~jopat_rl.envs.libero.make_libero_env`,
``flip_image=True``: a 180-degree rotation) so training frames and evaluation frames agree.

Why our own code: robomimic's ``SequenceDataset`` and LIBERO's dataset utilities read these files
for their own trainers (and pull in their stacks); JOPAT needs episodes in its
:class:`~jopat_rl.data.episode.Episode` form, the task string from ``problem_info``, and above all
the **state replay** that re-renders frames at any size and yields exact ground-truth tracks
(:func:`~jopat_rl.envs.libero.replay_states`,
:func:`~jopat_rl.envs.libero.libero_tracker`). h5py does the I/O.

Example (a one-demo file written and read back)::

    >>> import tempfile, pathlib, numpy as np
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "demo.hdf5"
    >>> demo = {"actions": np.zeros((4, 7)), "states": np.zeros((4, 5)),
    ...         "obs": {"agentview_rgb": np.zeros((4, 8, 8, 3), np.uint8)}}
    >>> _ = write_libero_hdf5(p, [demo], problem_info={"language_instruction": "open the drawer"},
    ...                       env_args={"bddl_file": "x.bddl"})
    >>> f = read_libero_hdf5(p)
    >>> f.demos, f.language, f.load_demo("demo_0")["states"].shape
    (['demo_0'], 'open the drawer', (4, 5))
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from jopat_rl import keys as K
from jopat_rl.data.episode import DataError, Episode, validate_episode
from jopat_rl.data.video import resize_frames

__all__ = ["LiberoDemoFile", "read_libero_hdf5", "write_libero_hdf5", "record_libero_demo", "LiberoHDF5Source",
           "language_from_bddl", "libero_task_metadata", "find_libero_task", "LIBERO_FPS", "LIBERO_STATE_DIM",
           "axisangle_to_quat", "env_state_from_demo", "libero_hdf5_files"]

LIBERO_FPS = 20.0  # LIBERO's control_freq (robosuite steps per second)


def _h5py():
    try:
        import h5py
    except ImportError as err:  # an optional extra: simulation alone needs no HDF5
        raise ImportError("reading LIBERO HDF5 demos needs h5py: pip install h5py (the [libero] extra)") from err
    return h5py


def language_from_bddl(text: str) -> str | None:
    """The ``(:language ...)`` instruction of a BDDL problem file, or ``None``."""
    m = re.search(r"\(:language\s+([^)]*)\)", text)
    return " ".join(m.group(1).split()) if m else None


def _attr_json(group, key: str, path) -> dict:
    if key not in group.attrs:
        raise DataError(f"{path}: data.attrs[{key!r}] is missing; a LIBERO demo file has {sorted(group.attrs)}")
    raw = group.attrs[key]
    raw = raw.decode() if isinstance(raw, bytes) else str(raw)
    try:
        return json.loads(raw)
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: data.attrs[{key!r}] is not JSON ({err})") from err


@dataclass
class LiberoDemoFile:
    """Metadata of one LIBERO demo file; :meth:`load_demo` reads one demo's arrays."""

    path: Path
    env_args: dict
    problem_info: dict
    bddl: str | None
    demos: list[str] = field(default_factory=list)

    @property
    def language(self) -> str:
        """The task instruction: ``problem_info["language_instruction"]``, else the bddl's ``:language``."""
        lang = self.problem_info.get("language_instruction")
        if isinstance(lang, (list, tuple)):  # some writers keep it as a word list
            lang = " ".join(str(w) for w in lang)
        if not lang and self.bddl:
            lang = language_from_bddl(self.bddl)
        if not lang:
            raise DataError(f"{self.path}: no task language: problem_info has no 'language_instruction' and the "
                            "bddl has no (:language ...)")
        return str(lang).strip().strip('"')

    def load_demo(self, demo: str, obs_keys: Sequence[str] | None = None, optional: Sequence[str] = ()) -> dict:
        """``{"actions", "states", "obs": {key: array}}`` of ``demo`` (all obs keys, or ``obs_keys``; those also in
        ``optional`` may be absent), plus ``"model_file"`` (the scene XML string) and ``"robot_states"`` when the
        demo has them."""
        h5py = _h5py()
        with h5py.File(self.path, "r") as f:
            if f"data/{demo}" not in f:
                raise KeyError(f"{self.path}: no demo {demo!r}; it has {self.demos}")
            g = f[f"data/{demo}"]
            for key in ("actions", "states"):
                if key not in g:
                    raise DataError(f"{self.path}: data/{demo}/{key} is missing; the demo has {sorted(g)}")
            obs = g["obs"] if "obs" in g else {}
            keys = list(obs) if obs_keys is None else list(obs_keys)
            keys = [k for k in keys if k in obs or k not in optional]
            missing = [k for k in keys if k not in obs]
            if missing:
                raise DataError(f"{self.path}: data/{demo}/obs/{missing[0]} is missing; obs has {sorted(obs)}")
            out = {"actions": np.asarray(g["actions"]), "states": np.asarray(g["states"]),
                   "obs": {k: np.asarray(obs[k]) for k in keys}}
            if "robot_states" in g:
                out["robot_states"] = np.asarray(g["robot_states"])
            if "model_file" in g.attrs:
                xml = g.attrs["model_file"]
                out["model_file"] = xml.decode() if isinstance(xml, bytes) else str(xml)
        T = out["actions"].shape[0]
        extra = [("robot_states", out["robot_states"])] if "robot_states" in out else []
        for name, arr in [("states", out["states"])] + extra + [(f"obs/{k}", v) for k, v in out["obs"].items()]:
            if arr.shape[0] != T:
                raise DataError(f"{self.path}: data/{demo}/{name} has {arr.shape[0]} steps, actions have {T}")
        return out


def read_libero_hdf5(path: str | os.PathLike) -> LiberoDemoFile:
    """Open a LIBERO demo file: ``env_args``, ``problem_info``, the bddl text and the demo names, in
    increasing demo number (``demo_2`` before ``demo_10``, as LIBERO's own reader orders them)."""
    h5py = _h5py()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"LIBERO demo file {path} does not exist")
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise DataError(f"{path}: no 'data' group; top-level keys are {sorted(f)}")
        g = f["data"]
        env_args, problem_info = _attr_json(g, "env_args", path), _attr_json(g, "problem_info", path)
        bddl = g.attrs.get("bddl_file_content")
        bddl = bddl.decode() if isinstance(bddl, bytes) else (str(bddl) if bddl is not None else None)
        names = [k for k in g if re.fullmatch(r"demo_\d+", k)]
    if bddl is None and env_args.get("bddl_file") and Path(env_args["bddl_file"]).is_file():
        bddl = Path(env_args["bddl_file"]).read_text()
    names.sort(key=lambda k: int(k[5:]))
    return LiberoDemoFile(path, env_args, problem_info, bddl, names)


def write_libero_hdf5(path: str | os.PathLike, demos: Sequence[dict], *, problem_info: dict, env_args: dict,
                      bddl_file_content: str | None = None) -> Path:
    """Write ``demos`` (dicts as :meth:`LiberoDemoFile.load_demo` returns, ``obs`` images raw as robosuite
    renders them; a ``"model_file"`` XML string goes to the demo's attribute, as in LIBERO's files) in
    LIBERO's layout; atomic (a temporary file renamed into place)."""
    h5py = _h5py()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("data")
            g.attrs["env_args"] = json.dumps(env_args)
            g.attrs["problem_info"] = json.dumps(problem_info)
            if bddl_file_content is not None:
                g.attrs["bddl_file_content"] = bddl_file_content
            g.attrs["macros_image_convention"] = "opengl"  # robosuite's bottom-up pixel rows
            total = 0
            for i, demo in enumerate(demos):
                d = g.create_group(f"demo_{i}")
                T = len(demo["actions"])
                d.attrs["num_samples"] = T
                if demo.get("model_file") is not None:
                    d.attrs["model_file"] = str(demo["model_file"])
                total += T
                d.create_dataset("actions", data=np.asarray(demo["actions"], np.float64))
                d.create_dataset("states", data=np.asarray(demo["states"], np.float64))
                for key in ("rewards", "dones", "robot_states"):
                    if key in demo:
                        d.create_dataset(key, data=np.asarray(demo[key]))
                o = d.create_group("obs")
                for key, v in demo.get("obs", {}).items():
                    o.create_dataset(key, data=np.asarray(v))
            g.attrs["num_demos"] = len(demos)
            g.attrs["total"] = total
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def record_libero_demo(env, actions) -> dict:
    """Roll ``env`` (:func:`~jopat_rl.envs.libero.make_libero_env`, reset here: init state + settle) through
    ``actions`` ``[T, 7]``, recording what LIBERO's demo files hold, before each action: the flattened
    sim ``states``, the raw ``agentview_rgb`` / ``eye_in_hand_rgb`` renders (when the env renders that
    camera), the proprioception as LIBERO's ``create_dataset.py`` stores it (``obs/ee_states`` with robosuite's
    ``quat2axisangle``, ``obs/gripper_states``, ``obs/joint_states``, and ``robot_states``) and the ``actions``,
    and the scene's ``model_file`` XML after the reset
    (:func:`~jopat_rl.envs.libero.libero_model_xml`, what robosuite's ``DataCollectionWrapper`` stores).
    Used to write test files; LIBERO's own demos come from teleoperation."""
    from robosuite.utils import transform_utils

    from jopat_rl.envs.libero import libero_control_env, libero_model_xml

    env.reset()
    ctrl = libero_control_env(env)
    model_file = libero_model_xml(env)
    obs = ctrl.env._get_observations()
    cams = {"agentview_rgb": "agentview_image", "eye_in_hand_rgb": "robot0_eye_in_hand_image"}
    states, images, rewards, dones = [], {k: [] for k, v in cams.items() if v in obs}, [], []
    actions = np.asarray(actions, np.float64)
    proprio = {"ee_states": [], "gripper_states": [], "joint_states": [], "robot_states": []}
    for a in actions:
        states.append(ctrl.get_sim_state())
        for k in images:
            images[k].append(np.array(obs[cams[k]], copy=True))
        pos, quat, grip = obs["robot0_eef_pos"], obs["robot0_eef_quat"], obs["robot0_gripper_qpos"]
        proprio["ee_states"].append(np.hstack([pos, transform_utils.quat2axisangle(np.array(quat, copy=True))]))
        proprio["gripper_states"].append(np.array(grip, copy=True))
        proprio["joint_states"].append(np.array(obs["robot0_joint_pos"], copy=True))
        proprio["robot_states"].append(np.concatenate([grip, pos, quat]))
        obs, r, done, _ = ctrl.step(a)
        rewards.append(float(r))
        dones.append(bool(ctrl.check_success()))
    return {"actions": actions, "states": np.stack(states), "rewards": np.asarray(rewards),
            "dones": np.asarray(dones, np.uint8), "robot_states": np.stack(proprio.pop("robot_states")),
            "obs": {**{k: np.stack(v) for k, v in images.items()}, **{k: np.stack(v) for k, v in proprio.items()}},
            "model_file": model_file}


def libero_task_metadata(task_suite: str, task_id: int) -> dict:
    """``problem_info``, ``env_args`` and ``bddl_file_content`` of a suite task, as LIBERO's demo files hold
    them (for :func:`write_libero_hdf5`)."""
    from libero.libero.envs import bddl_utils

    from jopat_rl.envs.libero import libero_bddl_path

    bddl = libero_bddl_path(task_suite, task_id)
    info = bddl_utils.get_problem_info(bddl)
    env_args = {"type": 1, "env_name": info["problem_name"], "problem_name": info["problem_name"],
                "bddl_file": bddl, "env_kwargs": {"controller": "OSC_POSE", "control_freq": int(LIBERO_FPS)}}
    return {"problem_info": {"problem_name": info["problem_name"], "domain_name": info["domain_name"],
                             "language_instruction": info["language_instruction"]},
            "env_args": env_args, "bddl_file_content": Path(bddl).read_text()}


def find_libero_task(bddl_file: str) -> tuple[str, int]:
    """``(suite, task_id)`` of the standard suite task whose bddl file is named like ``bddl_file``."""
    from libero.libero import benchmark

    from jopat_rl.envs.libero import LIBERO_MAX_STEPS, _suite

    name = Path(bddl_file).name
    for suite_name in LIBERO_MAX_STEPS:
        suite = _suite(suite_name)
        for i in range(suite.n_tasks):
            if suite.get_task(i).bddl_file == name:
                return suite_name, i
    raise KeyError(f"bddl file {name!r} is in none of the suites {list(LIBERO_MAX_STEPS)} "
                   f"({sorted(benchmark.get_benchmark_dict())} are known)")


def libero_hdf5_files(files) -> list[Path]:
    """The demo files ``files`` names: a folder (its ``*.hdf5``, sorted: LIBERO ships one file per task in a
    suite folder), one file, or a list of files. Nothing found is an error naming the path."""
    items = [files] if isinstance(files, (str, os.PathLike)) else list(files)
    out = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.glob("*.hdf5"))
            if not found:
                raise FileNotFoundError(f"{p}: a folder without *.hdf5 LIBERO demo files")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"LIBERO demo file or folder {p} does not exist")
    if not out:
        raise FileNotFoundError("no LIBERO demo files given")
    return out


LIBERO_STATE_DIM = 9  # the env's state: eef position (3), eef quaternion xyzw (4), gripper qpos (2)


def axisangle_to_quat(aa: np.ndarray) -> np.ndarray:
    """The inverse of robosuite's ``quat2axisangle`` (``[..., 3]`` -> xyzw ``[..., 4]``): LIBERO's ``ee_states`` store
    the end-effector orientation as axis-angle, with the angle ``2 acos(w)`` in ``[0, 2 pi]``, so the quaternion,
    its sign included, comes back exactly.

    >>> q = axisangle_to_quat(np.array([0.0, 0.0, np.pi / 2]))
    >>> np.round(q, 4).tolist()
    [0.0, 0.0, 0.7071, 0.7071]
    """
    aa = np.asarray(aa, np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    small = angle < 1e-12
    axis = np.where(small, 0.0, aa / np.where(small, 1.0, angle))
    return np.concatenate([axis * np.sin(angle / 2), np.where(small, 1.0, np.cos(angle / 2))], -1)


def env_state_from_demo(arrays: dict, where: str) -> np.ndarray:
    """A demo's proprioception ``[T, 9]`` in the env's layout (see the module docstring), from ``robot_states``
    (gripper, position, quaternion) or else ``obs/ee_states`` + ``obs/gripper_states``."""
    rs = arrays.get("robot_states")
    if rs is not None:
        if rs.ndim != 2 or rs.shape[1] != LIBERO_STATE_DIM:
            raise DataError(f"{where}: robot_states: expected [T, 9] (gripper qpos, eef position, eef quaternion), "
                            f"got {list(rs.shape)}")
        return np.concatenate([rs[:, 2:5], rs[:, 5:9], rs[:, 0:2]], 1).astype(np.float32)
    obs = arrays.get("obs", {})
    missing = [k for k in ("ee_states", "gripper_states") if k not in obs]
    if missing:
        raise DataError(f"{where}: state=True needs robot_states or obs/ee_states + obs/gripper_states; obs/"
                        f"{missing[0]} is missing (obs has {sorted(obs)})")
    ee, grip = obs["ee_states"], obs["gripper_states"]
    if ee.ndim != 2 or ee.shape[1] != 6 or grip.ndim != 2 or grip.shape[1] != 2:
        raise DataError(f"{where}: expected obs/ee_states [T, 6] and obs/gripper_states [T, 2], got "
                        f"{list(ee.shape)} and {list(grip.shape)}")
    return np.concatenate([ee[:, :3], axisangle_to_quat(ee[:, 3:]), grip], 1).astype(np.float32)


class LiberoHDF5Source:
    """Episodes from LIBERO demo files (one file per task, as LIBERO ships them); ids enumerate the
    files' demos in order.

    Args:
        paths: one or more ``.hdf5`` files.
        camera: the obs image key (``"agentview_rgb"`` or ``"eye_in_hand_rgb"``) for ``replay=False``, or a
            list of them: several views (``views [T, V, 3, H, W]``, ``pixels`` the first, which is tracked).
        size: ``(W, H)`` output size of the stored frames (``replay=False``; default: native).
        replay: re-render the recorded states in the LIBERO env instead of reading the stored frames:
            ``pixels`` at the env's ``image_size``, upright, and ``track_frames`` the simulator frames of
            the exact ground-truth tracker (:meth:`default_tracker`). A demo with a ``model_file`` is
            replayed in its own scene (:func:`~jopat_rl.envs.libero.libero_reset_from_xml`, the tracker
            rebuilt on it); without one, in the replay env's last reset's scene (fixtures may differ).
        image_size: the replay env's square frame size.
        task_suite, task_id: the replay env's task (default: found from ``env_args["bddl_file"]``).
        env: a LIBERO env (:func:`~jopat_rl.envs.libero.make_libero_env`) of the files' task to replay in,
            in place of building one (then all files must be of its task; it is not closed here).
        state: load the proprioception as ``state`` ``[T, 9]``, in the env's layout (module docstring).
        demos_per_task: keep the first ``n`` demos (in demo-number order) of every file, the paper's 10/25/50
            demos per task; a file with fewer is an error naming it.

    ``Episode.info`` holds ``task`` (the language instruction) and ``file``; :meth:`tasks` lists the
    language of every file, for ``JOPATConfig.task_names``; :meth:`task_index_map` maps episodes onto them.
    """

    def __init__(self, paths: str | os.PathLike | Sequence[str | os.PathLike], camera: str = "agentview_rgb",
                 size: tuple[int, int] | None = None, replay: bool = False, image_size: int = 224,
                 task_suite: str | None = None, task_id: int | None = None, env=None, state: bool = False,
                 demos_per_task: int | None = None):
        paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
        if not paths:
            raise ValueError("LiberoHDF5Source: paths is empty")
        cams = [camera] if isinstance(camera, str) else [str(c) for c in camera]
        if not cams or len(set(cams)) != len(cams):
            raise ValueError(f"LiberoHDF5Source: camera: expected one or more distinct obs image keys, got {cams}")
        if replay and len(cams) > 1:
            raise ValueError(f"LiberoHDF5Source: replay=True renders one camera; got camera={cams} (read the stored "
                             "frames of several cameras with replay=False)")
        self.files = [read_libero_hdf5(p) for p in paths]
        if demos_per_task is not None:
            if isinstance(demos_per_task, bool) or not isinstance(demos_per_task, int) or demos_per_task < 1:
                raise ValueError(f"demos_per_task: expected an integer >= 1, got {demos_per_task!r}")
            short = {str(f.path): len(f.demos) for f in self.files if len(f.demos) < demos_per_task}
            if short:
                raise ValueError(f"demos_per_task={demos_per_task}: these files have fewer demos: {short}")
        self.index = [(fi, d) for fi, f in enumerate(self.files) for d in f.demos[:demos_per_task]]
        empty = [str(f.path) for f in self.files if not f.demos]
        if empty:
            raise DataError(f"LIBERO demo files without a data/demo_<i> group: {empty}")
        self.camera_keys = cams
        self.camera, self.size, self.replay, self.image_size = cams[0], size, bool(replay), int(image_size)
        self.state = bool(state)
        self._task = (task_suite, task_id)
        self._env = self._env_file = self._gt = None
        self._own_env = env is None
        if env is not None:
            self._env, self._env_file = env, 0
            env.reset()  # the tracker binds to the model of this reset (LIBERO rebuilds it per reset)

    def episode_ids(self) -> list[int]:
        return list(range(len(self.index)))

    def __len__(self) -> int:
        return len(self.index)

    def tasks(self) -> list[str]:
        return [f.language for f in self.files]

    def task_of(self, episode_id: int) -> str:
        return self.files[self.index[episode_id][0]].language

    episode_task = task_of  # the name LeRobotSource and the recipes use

    def task_index_map(self, task_names: Sequence[str]) -> dict[int, int]:
        """``{episode_id: index of its file's language in task_names}``; a task missing from ``task_names`` (a
        model's ``JOPATConfig.task_names``) is an error listing the files' tasks."""
        index = {name: i for i, name in enumerate(task_names)}
        unknown = sorted(set(self.tasks()) - set(index))
        if unknown:
            raise ValueError(f"model.task_names {list(task_names)} lacks the tasks {unknown} of the LIBERO files; "
                             f"their tasks are {self.tasks()}")
        return {e: index[self.task_of(e)] for e in self.episode_ids()}

    @property
    def state_dim(self) -> int:
        return LIBERO_STATE_DIM if self.state else 0

    def num_frames(self, episode_id: int) -> int:
        """The demo's step count (its ``actions`` length), without reading its frames."""
        f, demo = self.files[self.index[episode_id][0]], self.index[episode_id][1]
        with _h5py().File(f.path, "r") as h:
            return int(h[f"data/{demo}/actions"].shape[0])

    @property
    def action_dim(self) -> int:
        """The width of the first demo's ``actions`` (7 in LIBERO: OSC delta pose + gripper)."""
        f, demo = self.files[self.index[0][0]], self.index[0][1]
        with _h5py().File(f.path, "r") as h:
            shape = h[f"data/{demo}/actions"].shape
        if len(shape) != 2:
            raise DataError(f"{f.path}: data/{demo}/actions: expected [T, A], got {list(shape)}")
        return int(shape[1])

    def cache_fingerprint(self) -> dict:
        """What the tracks of this source depend on (the track cache's key): each file's resolved path, size and
        content hash (first and last MiB), the camera and frame size, or the replay settings. Not ``state``."""
        from jopat_rl.hashing import sha256_file

        files = [[str(f.path.resolve()), f.path.stat().st_size, sha256_file(f.path, 1 << 20)] for f in self.files]
        return {"kind": "libero_hdf5", "files": files, "camera": self.camera, "size": self.size,
                "replay": self.replay, "image_size": self.image_size if self.replay else None,
                "task": list(self._task) if self.replay else None}

    def env(self, file_index: int = 0):
        """The replay env of file ``file_index`` (built once per task; ``frame_history=0``)."""
        from jopat_rl.envs.libero import make_libero_env

        if self._env is not None and (self._env_file == file_index or not self._own_env):
            return self._env
        self.close()
        suite, task_id = self._task
        if suite is None or task_id is None:
            suite, task_id = find_libero_task(self.files[file_index].env_args.get("bddl_file", ""))
        self._env = make_libero_env(suite, task_id, image_size=self.image_size, frame_history=0)
        self._env.reset()  # the tracker binds to the model of this reset (LIBERO rebuilds it per reset)
        self._env_file = file_index
        return self._env

    def default_tracker(self):
        if not self.replay:
            from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

            return LucasKanadeTracker()
        from jopat_rl.envs.libero import libero_tracker

        if self._gt is None:
            self._gt = libero_tracker(self.env(self._env_file or 0))
        return self._gt

    def load(self, episode_id: int) -> Episode:
        fi, demo = self.index[episode_id]
        f = self.files[fi]
        where = f"{f.path} {demo}"
        want = [] if self.replay else list(self.camera_keys)
        if self.state:
            want += [k for k in ("ee_states", "gripper_states") if k not in want]
        arrays = f.load_demo(demo, obs_keys=want, optional=("ee_states", "gripper_states") if self.state else ())
        actions = torch.as_tensor(arrays["actions"], dtype=torch.float32)
        track_frames = None
        if self.replay:
            from jopat_rl.envs.libero import replay_states

            if self._env_file != fi and self._own_env:
                self.env(fi)  # a new env: env() closes the old one and its tracker
            if arrays.get("model_file") is not None:  # the demo's scene; the tracker binds to the rebuilt model
                from jopat_rl.envs.libero import libero_reset_from_xml

                libero_reset_from_xml(self._env, arrays["model_file"])
                if self._gt is not None:
                    self._gt.close()
                    self._gt = None
            gt = self.default_tracker()
            out = replay_states(self._env, arrays["states"], observe=gt.observe)
            pixels, track_frames = out["pixels"], out["frames"]
        else:  # stored raw (OpenGL rows): rotate by 180 degrees like the env's flip_image=True
            views = [self._stored_frames(arrays, k, where) for k in self.camera_keys]
            for k, v in zip(self.camera_keys[1:], views[1:]):
                if v.shape != views[0].shape:
                    raise DataError(f"{where}: obs/{k} gives frames {list(v.shape)}, obs/{self.camera} "
                                    f"{list(views[0].shape)}: give size=(W, H)")
            pixels = views[0]
        d = {K.PIXELS: pixels, K.ACTION: actions}
        if not self.replay and len(self.camera_keys) > 1:
            d[K.VIEWS] = torch.stack(views, 1)
        if self.state:
            d[K.STATE] = torch.from_numpy(env_state_from_demo(arrays, where))
        data = TensorDict(d, [actions.shape[0]])
        validate_episode(data, where)
        return Episode(int(episode_id), data, LIBERO_FPS, f"{f.path.stem}_{demo}", track_frames=track_frames,
                       info={"task": f.language, "file": str(f.path)})

    def _stored_frames(self, arrays: dict, key: str, where: str) -> torch.Tensor:
        raw = arrays["obs"][key]
        if raw.ndim != 4 or raw.shape[-1] != 3 or raw.dtype != np.uint8:
            raise DataError(f"{where}: obs/{key}: expected uint8 [T, H, W, 3], got {raw.dtype} {list(raw.shape)}")
        up = np.ascontiguousarray(raw[:, ::-1, ::-1])
        return torch.from_numpy(np.ascontiguousarray(resize_frames(up, self.size).transpose(0, 3, 1, 2)))

    def close(self) -> None:
        if self._gt is not None:
            self._gt.close()
            self._gt = None
        if self._env is not None and self._own_env:
            self._env.close()
            self._env = self._env_file = None

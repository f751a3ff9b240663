"""LIBERO's demo files: the robomimic-layout HDF5 format, read and written (h5py does the I/O).

The episode source over these files is :class:`~jopat_rl.data.libero_hdf5.LiberoHDF5Source`.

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

from jopat_rl.data.episode import DataError

__all__ = ["LiberoDemoFile", "read_libero_hdf5", "write_libero_hdf5", "record_libero_demo", "language_from_bddl",
           "libero_task_metadata", "find_libero_task", "libero_hdf5_files", "LIBERO_FPS"]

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

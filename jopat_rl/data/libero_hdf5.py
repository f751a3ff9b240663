"""LIBERO's original demonstrations as an episode source: :class:`LiberoHDF5Source` reads and replays them.

The file format (robomimic-layout HDF5) is read and written by :mod:`jopat_rl.data.libero_files`.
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
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from jopat_rl import keys as K
from jopat_rl.data.episode import DataError, Episode, validate_episode
from jopat_rl.data.libero_files import (  # noqa: F401  (re-exported: one import for the LIBERO data)
    LIBERO_FPS,
    LiberoDemoFile,
    _h5py,
    find_libero_task,
    language_from_bddl,
    libero_hdf5_files,
    libero_task_metadata,
    read_libero_hdf5,
    record_libero_demo,
    write_libero_hdf5,
)
from jopat_rl.data.source import EpisodeSource
from jopat_rl.data.video import resize_frames

__all__ = ["LiberoDemoFile", "read_libero_hdf5", "write_libero_hdf5", "record_libero_demo", "LiberoHDF5Source",
           "language_from_bddl", "libero_task_metadata", "find_libero_task", "LIBERO_FPS", "LIBERO_STATE_DIM",
           "axisangle_to_quat", "env_state_from_demo", "libero_hdf5_files"]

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


class LiberoHDF5Source(EpisodeSource):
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

    ``Episode.info`` holds ``task`` (the language instruction) and ``file``; ``tasks`` lists the distinct
    languages of the files, in file order, for ``JOPATConfig.task_names``; :meth:`task_index_map` maps episodes
    onto them.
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
        self.camera_keys, self.description = cams, "the LIBERO files"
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

    @property
    def tasks(self) -> list[str]:
        return list(dict.fromkeys(f.language for f in self.files))

    def episode_task(self, episode_id: int) -> str:
        return self.files[self.index[episode_id][0]].language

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

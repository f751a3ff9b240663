"""Demonstrations from a LeRobot v3 dataset on local disk, as an :class:`~jopat_rl.data.source.EpisodeSource`.

:class:`LeRobotSource` reads metadata and actions with ``LeRobotDataset(repo_id, root=...)`` and
decodes the episode's slice of the v3 video file with :func:`jopat_rl.data.video.decode_video`,
by the ``from_timestamp``/``to_timestamp`` the dataset records (see :mod:`jopat_rl.data.video`
for why lerobot's own decoders are not used).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from jopat_rl import keys as K
from jopat_rl.data.episode import DataError, Episode, validate_episode
from jopat_rl.data.source import EpisodeSource
from jopat_rl.data.video import CorruptVideoError, decode_video, resize_frames

__all__ = ["LeRobotSource", "check_local_lerobot_root"]


def check_local_lerobot_root(root: str | os.PathLike, repo_id: str = "?") -> Path:
    """``root`` as a :class:`~pathlib.Path` if it holds a LeRobot v3 dataset on disk, else a clear
    :class:`FileNotFoundError`.

    Checked *before* ``LeRobotDataset`` is built: lerobot treats a missing or empty root as "not
    downloaded yet" and goes to the Hugging Face Hub (and creates ``root/meta`` on the way), which
    breaks the promise that a local dataset never touches the network.
    """
    if not isinstance(root, (str, os.PathLike)):
        raise TypeError(f"data.root (repo_id {repo_id!r}): expected the path of a local LeRobot v3 dataset folder, "
                        f"got {root!r}")
    root = Path(root).expanduser()
    what = (f"a LeRobot v3 dataset folder (meta/info.json, meta/episodes/*.parquet, data/*/*.parquet); "
            f"write one with LeRobotDataset.create(...) or download it yourself, e.g. "
            f"`huggingface-cli download --repo-type dataset {repo_id} --local-dir {root}`")
    if not root.is_dir():
        raise FileNotFoundError(f"data.root={str(root)!r} (repo_id {repo_id!r}) does not exist; expected {what}. "
                                "Nothing was downloaded: the LeRobot source never uses the network")
    missing = [p for p, ok in (("meta/info.json", (root / "meta" / "info.json").is_file()),
                               ("meta/episodes/*.parquet", any((root / "meta" / "episodes").rglob("*.parquet"))),
                               ("data/*/*.parquet", any((root / "data").rglob("*.parquet")))) if not ok]
    if missing:
        raise FileNotFoundError(f"data.root={str(root)!r} (repo_id {repo_id!r}) lacks {missing}; expected {what}. "
                                "Nothing was downloaded: the LeRobot source never uses the network")
    return root


class LeRobotSource(EpisodeSource):
    """Demonstrations from a LeRobot v3 dataset on local disk (``LeRobotDataset(repo_id, root=...)``).

    Args:
        repo_id, root: dataset id and local folder. The folder is checked first
            (:func:`check_local_lerobot_root`): no network access is ever made.
        camera_key: the video/image feature(s) to use: one key, e.g. ``"observation.images.front"``,
            or a list of keys (several cameras); ``None``: the dataset's first camera. The first
            camera is the tracked one: ``pixels`` (tracks, future latents) are its frames; with
            several cameras ``views`` ``[T, V, 3, H, W]`` holds all of them, in the given order.
        action_key: the action feature (``None`` for action-free use).
        size: ``(W, H)`` output size (default: native; several cameras must then agree).
        state_key: optional proprioception feature (e.g. ``"observation.state"``), loaded as ``state``.
        tasks: keep only the episodes of these task strings (default: all).
        demos_per_task: keep the first ``n`` episodes (by episode index) of every kept task, the
            paper's 10/25/50 demos per task; a task with fewer episodes is an error naming it.

    ``episode_task(e)`` is the episode's task string (LeRobot's ``task``) and ``tasks`` the dataset's
    task strings in its own task-index order; :meth:`task_index_map` maps them onto a model's
    ``JOPATConfig.task_names``. ``action_dim`` / ``state_dim`` are read from ``meta/info.json``
    (no decoding), so a recipe can refuse a wrong ``model.action_dim`` before any track work.

    Bad data raises :class:`DataError` naming the dataset file and episode: a feature missing from
    the parquet data, an episode whose row range or decoded frame count disagrees with the metadata,
    NaN/inf in actions or states, corrupt or truncated video (:class:`CorruptVideoError`).
    """

    def __init__(self, repo_id: str, root: str | os.PathLike, camera_key: str | Sequence[str] | None = None,
                 action_key: str | None = "action", size: tuple[int, int] | None = None,
                 state_key: str | None = None, tasks: Sequence[str] | None = None,
                 demos_per_task: int | None = None):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        root = check_local_lerobot_root(root, repo_id)
        self.dataset = LeRobotDataset(repo_id, root=root, video_backend="pyav", download_videos=False)
        self.root = root
        meta = self.dataset.meta
        keys = list(dict.fromkeys(list(meta.video_keys) + list(meta.camera_keys)))
        if camera_key is None:
            if not keys:
                raise ValueError(f"{repo_id}: no camera features; features are {list(meta.features)}")
            camera_key = keys[0]
        cams = [camera_key] if isinstance(camera_key, str) else [str(k) for k in camera_key]
        if not cams or len(set(cams)) != len(cams):
            raise ValueError(f"{repo_id}: camera_key: expected one or more distinct camera keys, got {cams}")
        for k in cams:
            if k not in meta.features:
                raise KeyError(f"{repo_id}: camera_key {k!r} not in features {list(meta.features)}; "
                               f"its cameras are {keys}")
        if size is None and len({tuple(meta.features[k]["shape"]) for k in cams}) > 1:
            raise ValueError(f"{repo_id}: cameras {cams} have different shapes "
                             f"{[tuple(meta.features[k]['shape']) for k in cams]}: give size=(W, H)")
        if action_key is not None and action_key not in meta.features:
            raise KeyError(f"{repo_id}: action_key {action_key!r} not in features {list(meta.features)}")
        if state_key is not None and state_key not in meta.features:
            raise KeyError(f"{repo_id}: state_key {state_key!r} not in features {list(meta.features)}")
        self.camera_keys = cams
        self.camera_key, self.action_key, self.size, self.state_key = cams[0], action_key, size, state_key
        self.repo_id = repo_id
        self.description = f"the LeRobot dataset {repo_id}"
        self.is_video = {k: k in meta.video_keys for k in cams}
        wanted = [k for k in (action_key, state_key, "episode_index") if k is not None]
        wanted += [k for k in cams if not self.is_video[k]]
        import pyarrow.parquet as pq

        for f in sorted((self.root / "data").rglob("*.parquet")):  # the files themselves, not the declared schema
            try:
                columns = set(pq.read_schema(f).names)
            except Exception as err:  # noqa: BLE001
                raise DataError(f"{repo_id}: {f}: unreadable parquet file ({err})") from err
            missing = [k for k in wanted if k not in columns]
            if missing:
                raise DataError(f"{repo_id}: {f}: columns {missing} are declared in meta/info.json but missing "
                                f"from this data file; it has {sorted(columns)}")
        # one pass over the episode metadata (``meta.episodes[e]`` reads a whole row each time)
        self._episode_tasks = [_first_task(t) for t in meta.episodes["tasks"]]
        self._ids = self._select(tasks, demos_per_task)

    # --- metadata (no decoding) ------------------------------------------------------------------
    def _feature_dim(self, key: str | None) -> int | None:
        if key is None:
            return None
        shape = tuple(self.dataset.meta.features[key]["shape"])
        if len(shape) != 1:
            raise DataError(f"{self.repo_id}: feature {key!r} has shape {shape} in meta/info.json; expected a vector")
        return int(shape[0])

    @property
    def action_dim(self) -> int | None:
        """The width of ``action_key`` as ``meta/info.json`` declares it (``None``: action-free)."""
        return self._feature_dim(self.action_key)

    @property
    def state_dim(self) -> int:
        """The width of ``state_key`` (0 without a state)."""
        return self._feature_dim(self.state_key) or 0

    @property
    def tasks(self) -> list[str]:
        """The dataset's task strings, in its task-index order (``meta/tasks.parquet``)."""
        t = self.dataset.meta.tasks
        return [str(name) for name in t.sort_values("task_index").index]

    def episode_task(self, episode_id: int) -> str:
        """The task string of an episode (its first, as LeRobot allows several)."""
        return self._episode_tasks[int(episode_id)]

    def _select(self, tasks: Sequence[str] | None, demos_per_task: int | None) -> list[int]:
        all_ids = [int(e) for e in self.dataset.meta.episodes["episode_index"]]
        if tasks is None and demos_per_task is None:
            return all_ids
        if demos_per_task is not None and (isinstance(demos_per_task, bool) or not isinstance(demos_per_task, int)
                                           or demos_per_task < 1):
            raise ValueError(f"demos_per_task: expected an integer >= 1, got {demos_per_task!r}")
        by_task: dict[str, list[int]] = {}
        for e in all_ids:
            by_task.setdefault(self.episode_task(e), []).append(e)
        wanted = list(tasks) if tasks is not None else [t for t in self.tasks if t in by_task]
        unknown = [t for t in wanted if t not in by_task]
        if unknown:
            raise ValueError(f"tasks: {unknown} are not tasks of the LeRobot dataset {self.repo_id}; "
                             f"its tasks are {self.tasks}")
        short = {t: len(by_task[t]) for t in wanted if demos_per_task is not None and len(by_task[t]) < demos_per_task}
        if short:
            raise ValueError(f"demos_per_task={demos_per_task}: the LeRobot dataset {self.repo_id} has fewer episodes "
                             f"for tasks {short}")
        ids = [e for t in wanted for e in sorted(by_task[t])[:demos_per_task]]
        return sorted(ids)

    # --- episodes ------------------------------------------------------------------------------------
    def _data_file(self, episode_id: int) -> str:
        try:
            return str(self.dataset.meta.get_data_file_path(int(episode_id)))
        except Exception:  # noqa: BLE001 - only used in messages
            return "data/*.parquet"

    def episode_ids(self) -> list[int]:
        return list(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def num_frames(self, episode_id: int) -> int:
        """The episode's frame count from ``meta/episodes`` (no decoding)."""
        ep = self.dataset.meta.episodes[int(episode_id)]
        return int(ep["dataset_to_index"]) - int(ep["dataset_from_index"])

    def _frames(self, key: str, episode_id: int, ep, rows, T: int) -> torch.Tensor:
        meta = self.dataset.meta
        if self.is_video[key]:
            t0, t1 = float(ep[f"videos/{key}/from_timestamp"]), float(ep[f"videos/{key}/to_timestamp"])
            video = self.root / meta.get_video_file_path(int(episode_id), key)
            try:
                frames, _ = decode_video(video, fps=meta.fps, start=t0, end=t1 - 0.5 / meta.fps, size=self.size)
            except CorruptVideoError as err:
                raise CorruptVideoError(f"{self.repo_id} episode {episode_id}: {err}") from err
            if frames.shape[0] != T:
                raise CorruptVideoError(f"{self.repo_id} episode {episode_id}: {video}: {T} rows but "
                                        f"{frames.shape[0]} decoded frames of {key} (truncated or corrupt video?)")
            return frames
        imgs = [np.asarray(x) for x in rows.with_format("numpy")[key]]  # image features stored in parquet
        arr = np.stack(imgs)
        if arr.dtype != np.uint8:
            arr = (arr * 255).round().clip(0, 255).astype(np.uint8) if arr.max() <= 1.0 else arr.astype(np.uint8)
        if arr.shape[1] == 3:
            arr = arr.transpose(0, 2, 3, 1)
        return torch.from_numpy(np.ascontiguousarray(resize_frames(arr, self.size).transpose(0, 3, 1, 2)))

    def load(self, episode_id: int) -> Episode:
        meta = self.dataset.meta
        ep = meta.episodes[int(episode_id)]
        lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        where = f"{self.repo_id} episode {episode_id} ({self._data_file(episode_id)})"
        n_rows = len(self.dataset.hf_dataset)
        if hi > n_rows or lo >= hi:
            raise DataError(f"{where}: meta/episodes says rows [{lo}, {hi}) but the data has {n_rows} rows "
                            "(truncated or mismatched parquet)")
        rows = self.dataset.hf_dataset.select(range(lo, hi))
        ep_col = np.asarray(rows.with_format("numpy")["episode_index"]).reshape(-1)
        if (ep_col != int(episode_id)).any():
            raise DataError(f"{where}: rows [{lo}, {hi}) hold episode_index {sorted(set(ep_col.tolist()))[:5]}, "
                            f"not {episode_id} (mismatched metadata and data)")
        T = hi - lo
        views = [self._frames(k, episode_id, ep, rows, T) for k in self.camera_keys]
        for k, frames in zip(self.camera_keys, views):
            if frames.shape[0] != T:
                raise DataError(f"{where}: {T} rows but {frames.shape[0]} frames of {k}")
            if frames.shape[1:] != views[0].shape[1:]:
                raise DataError(f"{where}: camera {k} gives frames {list(frames.shape[1:])}, camera "
                                f"{self.camera_keys[0]} {list(views[0].shape[1:])}: give size=(W, H)")
        d = {K.PIXELS: views[0]}
        if len(views) > 1:
            d[K.VIEWS] = torch.stack(views, 1)
        for key, out in ((self.action_key, K.ACTION), (self.state_key, K.STATE)):
            if key is not None:
                d[out] = torch.as_tensor(np.stack(rows.with_format("numpy")[key]).astype(np.float32))
        data = TensorDict(d, [T])
        validate_episode(data, where)
        return Episode(int(episode_id), data, float(meta.fps), f"episode_{episode_id}",
                       info={"task": self.episode_task(episode_id)})


def _first_task(tasks) -> str:
    """An episode's ``tasks`` entry (a list of strings, or one string) -> its first task string."""
    return str(tasks[0] if isinstance(tasks, (list, tuple)) or hasattr(tasks, "__array__") else tasks)

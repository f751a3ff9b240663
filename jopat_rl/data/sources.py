"""Episode sources for the JOPAT data pipeline: LeRobot v3 datasets, video folders, Meta-World experts.

Every source is a sequence of episodes addressed by an integer ``episode_id`` (stable across
runs, used for sharding and cache names):

* ``source.episode_ids()`` -> ``list[int]``;
* ``source.load(episode_id)`` -> :class:`Episode` with ``data`` = TensorDict ``[T]`` holding
  ``pixels`` uint8 ``[T, 3, H, W]`` and, for demonstrations, ``action`` float ``[T, A]``;
  ``track_frames`` = what the source's tracker consumes (pixels, or ``SimFrame`` s);
* ``source.default_tracker()`` -> the tracker tracks should come from (LK for ordinary video,
  simulator ground truth for :class:`MetaWorldExpertSource`, in the frames' own upright image).

:class:`LeRobotSource` reads metadata and actions with ``LeRobotDataset(repo_id, root=...)`` and
decodes the episode's slice of the v3 video file with :func:`jopat_rl.data.video.decode_video`,
by the ``from_timestamp``/``to_timestamp`` the dataset records (see :mod:`jopat_rl.data.video`
for why lerobot's own decoders are not used).

Example (a folder with one mp4)::

    >>> import numpy as np, tempfile, pathlib
    >>> from jopat_rl.data.video import encode_video
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> encode_video(d / "a.mp4", np.stack([np.full((32, 32, 3), i * 8, np.uint8) for i in range(30)]), fps=30)
    >>> ep = VideoFolderSource(d, size=(16, 16), fps=10).load(0)
    >>> tuple(ep.data["pixels"].shape), ep.fps
    ((10, 3, 16, 16), 10.0)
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
from jopat_rl.data.video import CorruptVideoError, decode_video, resize_frames

__all__ = ["VideoFolderSource", "LeRobotSource", "MetaWorldExpertSource", "EpisodeListSource"]


class VideoFolderSource:
    """Action-free episodes from a folder of ordinary videos (sorted by name; id = position).

    Args:
        folder: directory with videos.
        size: ``(W, H)`` output size (default: native).
        fps: target frame rate (default: native).
        pattern: glob for the files.
    """

    def __init__(self, folder: str | os.PathLike, size: tuple[int, int] | None = (224, 224),
                 fps: float | None = None, pattern: str = "*.mp4"):
        self.folder = Path(folder)
        self.files = sorted(self.folder.glob(pattern))
        if not self.files:
            raise FileNotFoundError(f"{self.folder}: no files match {pattern!r}")
        self.size, self.fps = size, fps

    def episode_ids(self) -> list[int]:
        return list(range(len(self.files)))

    def __len__(self) -> int:
        return len(self.files)

    def load(self, episode_id: int) -> Episode:
        try:
            frames, fps = decode_video(self.files[episode_id], fps=self.fps, size=self.size)
        except CorruptVideoError as err:
            raise CorruptVideoError(f"episode {episode_id}: {err}") from err
        data = TensorDict({K.PIXELS: frames}, [frames.shape[0]])
        validate_episode(data, f"episode {episode_id} ({self.files[episode_id]})")
        return Episode(episode_id, data, fps, self.files[episode_id].name)

    def default_tracker(self):
        from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

        return LucasKanadeTracker()


class LeRobotSource:
    """Demonstrations from a LeRobot v3 dataset on local disk (``LeRobotDataset(repo_id, root=...)``).

    Args:
        repo_id, root: dataset id and local folder (no network access is made).
        camera_key: the video feature to use, e.g. ``"observation.images.front"``.
        action_key: the action feature (``None`` for action-free use).
        size: ``(W, H)`` output size (default: native).
        state_key: optional proprioception feature (e.g. ``"observation.state"``), loaded as ``state``.

    Bad data raises :class:`DataError` naming the dataset file and episode: a feature missing from
    the parquet data, an episode whose row range or decoded frame count disagrees with the metadata,
    NaN/inf in actions or states, corrupt or truncated video (:class:`CorruptVideoError`).
    """

    def __init__(self, repo_id: str, root: str | os.PathLike, camera_key: str | None = None,
                 action_key: str | None = "action", size: tuple[int, int] | None = None,
                 state_key: str | None = None):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.dataset = LeRobotDataset(repo_id, root=root, video_backend="pyav")
        self.root = Path(root)
        meta = self.dataset.meta
        keys = list(meta.video_keys) + list(meta.camera_keys)
        if camera_key is None:
            if not keys:
                raise ValueError(f"{repo_id}: no camera features; features are {list(meta.features)}")
            camera_key = keys[0]
        if camera_key not in meta.features:
            raise KeyError(f"{repo_id}: camera_key {camera_key!r} not in features {list(meta.features)}")
        if action_key is not None and action_key not in meta.features:
            raise KeyError(f"{repo_id}: action_key {action_key!r} not in features {list(meta.features)}")
        if state_key is not None and state_key not in meta.features:
            raise KeyError(f"{repo_id}: state_key {state_key!r} not in features {list(meta.features)}")
        self.camera_key, self.action_key, self.size, self.state_key = camera_key, action_key, size, state_key
        self.repo_id = repo_id
        self.is_video = camera_key in meta.video_keys
        wanted = [k for k in (action_key, state_key, None if self.is_video else camera_key, "episode_index")
                  if k is not None]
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

    def _data_file(self, episode_id: int) -> str:
        try:
            return str(self.dataset.meta.get_data_file_path(int(episode_id)))
        except Exception:  # noqa: BLE001 - only used in messages
            return "data/*.parquet"

    def episode_ids(self) -> list[int]:
        return [int(e) for e in self.dataset.meta.episodes["episode_index"]]

    def __len__(self) -> int:
        return self.dataset.meta.total_episodes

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
        if self.is_video:
            k = self.camera_key
            t0, t1 = float(ep[f"videos/{k}/from_timestamp"]), float(ep[f"videos/{k}/to_timestamp"])
            video = self.root / meta.get_video_file_path(int(episode_id), k)
            try:
                frames, _ = decode_video(video, fps=meta.fps, start=t0, end=t1 - 0.5 / meta.fps, size=self.size)
            except CorruptVideoError as err:
                raise CorruptVideoError(f"{self.repo_id} episode {episode_id}: {err}") from err
            if frames.shape[0] != T:
                raise CorruptVideoError(f"{self.repo_id} episode {episode_id}: {video}: {T} rows but "
                                        f"{frames.shape[0]} decoded frames of {k} (truncated or corrupt video?)")
        else:  # image features stored in parquet
            imgs = [np.asarray(x) for x in rows.with_format("numpy")[self.camera_key]]
            arr = np.stack(imgs)
            if arr.dtype != np.uint8:
                arr = (arr * 255).round().clip(0, 255).astype(np.uint8) if arr.max() <= 1.0 else arr.astype(np.uint8)
            if arr.shape[1] == 3:
                arr = arr.transpose(0, 2, 3, 1)
            frames = torch.from_numpy(np.ascontiguousarray(resize_frames(arr, self.size).transpose(0, 3, 1, 2)))
        if frames.shape[0] != T:
            raise DataError(f"{where}: {T} rows but {frames.shape[0]} frames of {self.camera_key}")
        d = {K.PIXELS: frames}
        for key, out in ((self.action_key, K.ACTION), (self.state_key, K.STATE)):
            if key is not None:
                d[out] = torch.as_tensor(np.stack(rows.with_format("numpy")[key]).astype(np.float32))
        data = TensorDict(d, [T])
        validate_episode(data, where)
        return Episode(int(episode_id), data, float(meta.fps), f"episode_{episode_id}")

    def default_tracker(self):
        from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

        return LucasKanadeTracker()


class EpisodeListSource:
    """In-memory episodes (TensorDicts ``[T]``); ids are list positions. Handy for tests and tools."""

    def __init__(self, episodes: Sequence[TensorDict], fps: float = 10.0, tracker=None,
                 size: tuple[int, int] | None = None, validate: bool = True):
        self.episodes, self.fps, self._tracker = list(episodes), fps, tracker
        self.size, self.validate = size, validate

    def episode_ids(self) -> list[int]:
        return list(range(len(self.episodes)))

    def __len__(self) -> int:
        return len(self.episodes)

    def load(self, episode_id: int) -> Episode:
        if self.validate:
            validate_episode(self.episodes[episode_id], f"episode {episode_id}", self.size)
        return Episode(episode_id, self.episodes[episode_id], self.fps, f"episode_{episode_id}")

    def default_tracker(self):
        if self._tracker is not None:
            return self._tracker
        from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

        return LucasKanadeTracker()


class MetaWorldExpertSource:
    """Scripted-expert Meta-World episodes, collected through :class:`~jopat_rl.envs.metaworld.MetaWorldEnv`
    and a torchrl ``Collector``, with simulator ground-truth tracks in the same (upright) image.

    Episode ``i`` is reproducible: layout ``MT1(task, seed).train_tasks[i % 50]`` (the env's
    ``layout``), ``env.set_seed(seed + i)``, and :func:`~jopat_rl.experts.make_metaworld_expert`
    with Gaussian action noise ``noise`` re-seeded with ``seed + i``; one trajectory of exactly
    ``steps`` steps (no termination on success) comes from
    :func:`~jopat_rl.data.collect.collect_trajectory`. ``pixels[t]`` is the env's ``"pixels"`` (its
    defaults: ``corner*`` cameras upright) before ``action[t]``. ``track_frames`` are the
    :class:`~jopat_rl.tracks.sim_ground_truth.SimFrame` s the tracker renders from the env's
    per-step ``("sim", "physics_state")`` right after the rollout (Meta-World keeps per-layout
    body and site positions in the model, so replaying later, after another reset, would not do);
    ``info["success"]``: the expert succeeded at some step.

    Example::

        >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
        'egl'
        >>> src = MetaWorldExpertSource("reach-v3", num_episodes=1, steps=5, size=(32, 32))
        >>> ep = src.load(0)
        >>> tuple(ep.data["pixels"].shape), tuple(ep.data["action"].shape), len(ep.track_frames)
        ((5, 3, 32, 32), (5, 4), 5)
        >>> src.close()
    """

    def __init__(self, task: str = "reach-v3", num_episodes: int = 2, steps: int = 40, camera: str = "corner",
                 size: tuple[int, int] = (224, 224), seed: int = 0, noise: float = 0.0):
        from jopat_rl.envs.metaworld import MetaWorldEnv
        from jopat_rl.experts import make_metaworld_expert

        self.task, self.num_episodes, self.steps, self.camera = task, num_episodes, steps, camera
        self.size, self.seed, self.noise = tuple(size), seed, noise
        w, h = self.size
        self.env = MetaWorldEnv(task, seed=seed, camera=camera, image_size=(h, w), max_steps=steps, layout=0,
                                terminate_on_success=False, sim_state=True)
        self.policy = make_metaworld_expert(task, noise=noise)
        self._gt = None

    def episode_ids(self) -> list[int]:
        return list(range(self.num_episodes))

    def __len__(self) -> int:
        return self.num_episodes

    def default_tracker(self):
        from jopat_rl.tracks.sim_ground_truth import SimGroundTruthTracker

        if self._gt is None:
            self._gt = SimGroundTruthTracker.from_env(self.env)
        return self._gt

    def rollout(self, episode_id: int) -> TensorDict:
        """The collector's trajectory ``[steps]`` of episode ``episode_id`` (all env keys)."""
        from jopat_rl.data.collect import collect_trajectory

        self.env.layout = episode_id % self.env.num_layouts
        return collect_trajectory(self.env, self.policy, self.seed + episode_id, frames_per_batch=self.steps)

    def load(self, episode_id: int) -> Episode:
        traj = self.rollout(episode_id)
        gt = self.default_tracker()
        # replay now: the model holds this layout's body/site positions (the collector's closing
        # reset keeps them, as env.layout is fixed); depth and segmentation come out rotated like "pixels"
        frames = [gt.observe_state(x) for x in traj.get(("sim", "physics_state")).numpy()]
        data = TensorDict({K.PIXELS: traj.get(K.PIXELS), K.ACTION: traj.get(K.ACTION)}, [traj.shape[0]])
        success = bool(traj.get(("next", K.SUCCESS)).any())
        return Episode(episode_id, data, self.env.fps, f"{self.task}_{episode_id}", track_frames=frames,
                       info={"success": success})

    def close(self) -> None:
        if self._gt is not None:
            self._gt.close()
            self._gt = None
        self.env.close(raise_if_closed=False)

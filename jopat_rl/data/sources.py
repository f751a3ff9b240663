"""Episode sources for the JOPAT data pipeline: LeRobot v3 datasets, video folders, simulator rollouts.

Every source is a sequence of episodes addressed by an integer ``episode_id`` (stable across
runs, used for sharding and cache names):

* ``source.episode_ids()`` -> ``list[int]``;
* ``source.load(episode_id)`` -> :class:`Episode` with ``data`` = TensorDict ``[T]`` holding
  ``pixels`` uint8 ``[T, 3, H, W]`` and, for demonstrations, ``action`` float ``[T, A]``;
  ``track_frames`` = what the source's tracker consumes (pixels, or ``SimFrame`` s);
* ``source.default_tracker()`` -> the tracker tracks should come from (LK for ordinary video,
  simulator ground truth for rollouts).

Video decoding uses PyAV (it bundles FFmpeg). lerobot's own decoders are not used for frames:
its ``pyav`` backend is broken against torchvision 0.29 and ``torchcodec`` needs the FFmpeg
shared libraries (missing on the reference machine), so :class:`LeRobotSource` reads metadata
and actions with ``LeRobotDataset(repo_id, root=...)`` and decodes the episode's slice of the v3
video file itself, by the ``from_timestamp``/``to_timestamp`` the dataset records.

Example (a folder with one mp4)::

    >>> import av, numpy as np, tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with av.open(str(d / "a.mp4"), "w") as c:
    ...     s = c.add_stream("libx264", rate=30); s.width = s.height = 32; s.pix_fmt = "yuv420p"
    ...     for i in range(30):
    ...         f = av.VideoFrame.from_ndarray(np.full((32, 32, 3), i * 8, np.uint8), format="rgb24")
    ...         _ = [c.mux(p) for p in s.encode(f)]
    ...     _ = [c.mux(p) for p in s.encode()]
    >>> ep = VideoFolderSource(d, size=(16, 16), fps=10).load(0)
    >>> tuple(ep.data["pixels"].shape), ep.fps
    ((10, 3, 16, 16), 10.0)
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from jopat_rl import keys as K

__all__ = ["Episode", "decode_video", "VideoFolderSource", "LeRobotSource", "MetaWorldRolloutSource",
           "EpisodeListSource", "DataError", "CorruptVideoError", "validate_episode"]


class DataError(ValueError):
    """Bad input data; the message names the file and/or episode."""


class CorruptVideoError(DataError):
    """A video file cannot be decoded, or decodes to fewer frames than it declares."""


def validate_episode(data: TensorDict, where: str, size: tuple[int, int] | None = None) -> None:
    """Raise :class:`DataError` (prefixed with ``where``, e.g. ``"episode 3 (clip.mp4)"``) unless
    ``pixels`` is uint8 ``[T, 3, H, W]`` (``size = (W, H)`` if given) and every other float entry is
    finite with ``T`` rows."""
    px = data.get(K.PIXELS, None)
    if px is None:
        raise DataError(f"{where}: no {K.PIXELS!r} entry; has {sorted(map(str, data.keys()))}")
    shape = tuple(px.shape)
    if px.ndim != 4 or shape[1] != 3:
        hint = " (channels last? expected channels first [T, 3, H, W])" if px.ndim == 4 and shape[-1] == 3 else ""
        raise DataError(f"{where}: {K.PIXELS!r}: expected [T, 3, H, W], got {list(shape)}{hint}")
    if px.dtype != torch.uint8:
        raise DataError(f"{where}: {K.PIXELS!r}: expected dtype uint8 (0-255), got {px.dtype}")
    if size is not None and (shape[3], shape[2]) != tuple(size):
        raise DataError(f"{where}: {K.PIXELS!r}: expected frames of W x H = {size[0]} x {size[1]}, "
                        f"got {shape[3]} x {shape[2]}")
    for key, value in data.items(True, True):
        if key == K.PIXELS or not isinstance(value, torch.Tensor):
            continue
        if value.shape[0] != shape[0]:
            raise DataError(f"{where}: {key!r} has {value.shape[0]} rows but there are {shape[0]} frames")
        if value.is_floating_point() and not torch.isfinite(value).all():
            bad = (~torch.isfinite(value)).reshape(value.shape[0], -1).any(-1).nonzero().reshape(-1)
            raise DataError(f"{where}: {key!r} has NaN or inf at rows {bad[:10].tolist()}"
                            f"{' ...' if len(bad) > 10 else ''} ({len(bad)} of {value.shape[0]})")


@dataclass
class Episode:
    """One episode: ``data`` TensorDict ``[T]`` (``pixels``, optional ``action``) + tracker input."""

    episode_id: int
    data: TensorDict
    fps: float
    name: str = ""
    track_frames: Any = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.track_frames is None:
            self.track_frames = self.data[K.PIXELS]


def _resize(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    import cv2

    if size is None:
        return frames
    w, h = size
    if frames.shape[1:3] == (h, w):
        return frames
    interp = cv2.INTER_AREA if frames.shape[1] > h else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (w, h), interpolation=interp) for f in frames])


def _resample(times: np.ndarray, fps: float, start: float | None = None, end: float | None = None) -> np.ndarray:
    """Indices of the source frames nearest to ``start + k / fps`` for ``start + k/fps <= end``."""
    start = times[0] if start is None else start
    end = times[-1] if end is None else end
    n = int(np.floor((end - start) * fps + 1e-6)) + 1
    targets = start + np.arange(n) / fps
    pos = np.clip(np.searchsorted(times, targets), 1, len(times) - 1)
    left, right = times[pos - 1], times[pos]
    return np.where(np.abs(targets - left) <= np.abs(right - targets), pos - 1, pos)


def decode_video(path: str | os.PathLike, fps: float | None = None, size: tuple[int, int] | None = None,
                 start: float | None = None, end: float | None = None) -> tuple[torch.Tensor, float]:
    """Decode an ordinary video with PyAV into uint8 ``[T, 3, H, W]``, resized to ``size = (W, H)``
    and resampled to ``fps`` (nearest source frame to each target time) between ``start`` and ``end``
    seconds (inclusive, default: whole video). Returns ``(frames, fps_out)``."""
    import av

    frames, times = [], []
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise CorruptVideoError(f"{path}: no video stream")
            stream = c.streams.video[0]
            src_fps = float(stream.average_rate) if stream.average_rate else None
            declared = int(stream.frames or 0)
            for fr in c.decode(stream):
                t = float(fr.time) if fr.time is not None else len(times) / (src_fps or 30.0)
                if start is not None and t < start - 1e-3:
                    continue
                if end is not None and t > end + 1e-3:
                    break
                frames.append(fr.to_ndarray(format="rgb24"))
                times.append(t)
    except av.error.FFmpegError as err:
        raise CorruptVideoError(f"{path}: corrupt or truncated video, decoding failed after {len(frames)} "
                                f"frames: {err}") from err
    if not frames:
        raise CorruptVideoError(f"{path}: no video frames decoded (start={start}, end={end})")
    if start is None and end is None and declared and len(frames) < declared:
        raise CorruptVideoError(f"{path}: truncated video: {len(frames)} of the {declared} declared frames decoded")
    arr, times = np.stack(frames), np.asarray(times)
    out_fps = src_fps or (len(times) - 1) / max(times[-1] - times[0], 1e-6)
    if fps is not None:
        arr = arr[_resample(times, fps, start=times[0], end=times[-1])]
        out_fps = float(fps)
    arr = _resize(arr, size)
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(0, 3, 1, 2))), float(out_fps)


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
            frames = torch.from_numpy(np.ascontiguousarray(_resize(arr, self.size).transpose(0, 3, 1, 2)))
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


class MetaWorldRolloutSource:
    """Scripted-expert Meta-World rollouts with simulator ground-truth tracks.

    Built on ``metaworld`` directly (not on an env wrapper): episode ``i`` uses
    ``MT1(task, seed).train_tasks[i % 50]``, runs the scripted policy (plus Gaussian action noise
    ``noise`` seeded by ``i``) for ``steps`` steps, renders RGB with ``mujoco.Renderer`` (shadows,
    reflections and MSAA off) and records a :class:`~jopat_rl.tracks.sim_ground_truth.SimFrame` per
    step. ``pixels[t]`` is the observation before ``action[t]``.
    """

    def __init__(self, task: str = "reach-v3", num_episodes: int = 2, steps: int = 40, camera: str = "corner",
                 size: tuple[int, int] = (224, 224), seed: int = 0, noise: float = 0.0):
        import metaworld

        self.task, self.num_episodes, self.steps, self.camera = task, num_episodes, steps, camera
        self.size, self.seed, self.noise = size, seed, noise
        self.benchmark = metaworld.MT1(task, seed=seed)
        self.env = self.benchmark.train_classes[task]()
        self._gt = None
        self._rgb = None

    def episode_ids(self) -> list[int]:
        return list(range(self.num_episodes))

    def __len__(self) -> int:
        return self.num_episodes

    def default_tracker(self):
        from jopat_rl.tracks.sim_ground_truth import SimGroundTruthTracker

        if self._gt is None:
            w, h = self.size
            self._gt = SimGroundTruthTracker(self.env.unwrapped.model, self.camera, w, h)
        return self._gt

    def load(self, episode_id: int) -> Episode:
        import mujoco
        from metaworld.policies import ENV_POLICY_MAP

        env = self.env
        env.set_task(self.benchmark.train_tasks[episode_id % len(self.benchmark.train_tasks)])
        obs, _ = env.reset(seed=self.seed + episode_id)
        m, d = env.unwrapped.model, env.unwrapped.data
        gt = self.default_tracker()
        if self._rgb is None:
            w, h = self.size
            m.vis.quality.offsamples = 0
            self._rgb = mujoco.Renderer(m, h, w)
            self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        policy = ENV_POLICY_MAP[self.task]()
        rng = np.random.default_rng(self.seed * 100003 + episode_id)
        pixels, actions, sim = [], [], []
        success = False
        for _ in range(self.steps):
            self._rgb.update_scene(d, camera=gt.cam_id)
            pixels.append(self._rgb.render().copy())
            sim.append(gt.observe(d))
            a = np.clip(policy.get_action(obs) + self.noise * rng.standard_normal(4), -1, 1).astype(np.float32)
            actions.append(a)
            obs, _, _, _, info = env.step(a)
            success = success or bool(info.get("success", 0))
        px = torch.from_numpy(np.stack(pixels)).permute(0, 3, 1, 2).contiguous()
        data = TensorDict({K.PIXELS: px, K.ACTION: torch.from_numpy(np.stack(actions))}, [self.steps])
        return Episode(episode_id, data, float(1 / (m.opt.timestep * env.unwrapped.frame_skip)),
                       f"{self.task}_{episode_id}", track_frames=sim, info={"success": success})

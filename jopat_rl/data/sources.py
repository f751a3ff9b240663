"""Episode sources for the JOPAT data pipeline: LeRobot v3 datasets, video folders, Meta-World experts.

Every source follows :class:`~jopat_rl.data.source.EpisodeSource`: a sequence of episodes addressed by
an integer ``episode_id`` (stable across runs, used for sharding and cache names);
``source.load(episode_id)`` gives an :class:`Episode` with ``data`` = TensorDict ``[T]`` holding
``pixels`` uint8 ``[T, 3, H, W]`` and, for demonstrations, ``action`` float ``[T, A]``, and
``track_frames`` = what the source's tracker consumes (pixels, or ``SimFrame`` s);
``source.default_tracker()`` is LK for ordinary video and simulator ground truth for
:class:`MetaWorldExpertSource` (in the frames' own upright image). :class:`MemoSource` keeps the
loaded episodes of another source in memory.

:class:`LeRobotSource` lives in :mod:`jopat_rl.data.lerobot_source`.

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

import math
import numbers
import os
from pathlib import Path
from typing import Sequence

from tensordict import TensorDict

from jopat_rl import keys as K
from jopat_rl.data.episode import Episode, validate_episode
from jopat_rl.data.lerobot_source import LeRobotSource, check_local_lerobot_root
from jopat_rl.data.source import EpisodeSource
from jopat_rl.data.video import CorruptVideoError, decode_video

__all__ = ["VideoFolderSource", "LeRobotSource", "check_local_lerobot_root", "MetaWorldExpertSource", "EpisodeListSource",
           "MemoSource"]


class VideoFolderSource(EpisodeSource):
    """Action-free episodes from a folder of ordinary videos (sorted by name; id = position).

    Args:
        folder: directory with videos.
        size: ``(W, H)`` output size, two positive integers (``None``: native).
        fps: target frame rate, finite and > 0, at most each video's own rate (resampling keeps the
            nearest source frame, so a higher rate would only repeat frames); ``None``: native.
        pattern: glob for the files.
    """

    def __init__(self, folder: str | os.PathLike, size: tuple[int, int] | None = (224, 224),
                 fps: float | None = None, pattern: str = "*.mp4"):
        self.folder = Path(folder)
        self.files = sorted(self.folder.glob(pattern))
        if not self.files:
            raise FileNotFoundError(f"{self.folder}: no files match {pattern!r}")
        self.size, self.fps = _check_size(size), _check_fps(fps)
        self.description = f"the video folder {self.folder}"

    def episode_ids(self) -> list[int]:
        return list(range(len(self.files)))

    def __len__(self) -> int:
        return len(self.files)

    def load(self, episode_id: int) -> Episode:
        try:
            frames, fps = decode_video(self.files[episode_id], fps=self.fps, size=self.size, refuse_upsampling=True)
        except CorruptVideoError as err:
            raise CorruptVideoError(f"episode {episode_id}: {err}") from err
        data = TensorDict({K.PIXELS: frames}, [frames.shape[0]])
        validate_episode(data, f"episode {episode_id} ({self.files[episode_id]})")
        return Episode(episode_id, data, fps, self.files[episode_id].name)


def _check_fps(fps):
    """``fps`` as a float, or None; 0, negative, NaN or inf rates give 1, 0 or endless frames."""
    if fps is None:
        return None
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"VideoFolderSource fps: expected None (the video's own rate) or a finite rate > 0, "
                         f"got {fps!r}")
    return float(fps)


def _check_size(size):
    """``size`` as ``(W, H)`` positive ints, or None; ``(0, 0)`` would fail inside OpenCV's resize."""
    if size is None:
        return None
    ok = (isinstance(size, Sequence) and len(size) == 2
          and all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and v > 0 for v in size))
    if not ok:
        raise ValueError(f"VideoFolderSource size: expected None (native) or (W, H), two integers > 0, got {size!r}")
    return tuple(int(v) for v in size)


class EpisodeListSource(EpisodeSource):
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
        return self._tracker if self._tracker is not None else super().default_tracker()

    @property
    def action_dim(self) -> int | None:
        """The width of the first episode's ``action`` (``None``: no actions)."""
        first = self.episodes[0] if self.episodes else None
        return None if first is None or K.ACTION not in first.keys() else int(first[K.ACTION].shape[-1])


class MetaWorldExpertSource(EpisodeSource):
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
        self.camera_keys, self.description = [camera], f"the Meta-World expert of {task}"

    def episode_ids(self) -> list[int]:
        return list(range(self.num_episodes))

    def __len__(self) -> int:
        return self.num_episodes

    def num_frames(self, episode_id: int) -> int:
        return self.steps  # one trajectory of exactly ``steps`` steps per episode

    @property
    def tasks(self) -> list[str]:
        return [self.task]

    def episode_task(self, episode_id: int) -> str:
        return self.task

    @property
    def action_dim(self) -> int:
        return int(self.env.action_spec.shape[-1])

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


class MemoSource(EpisodeSource):
    """Wraps an episode source and keeps each loaded episode's frames/actions in memory, so the
    track extraction and the sample building roll each simulator episode out only once.
    (The per-step simulator frames the ground-truth tracker needs are not kept: a kept episode's
    ``track_frames`` are its pixels.) Everything else is the wrapped source's."""

    def __init__(self, source: EpisodeSource):
        self.source = source
        self.episodes: dict[int, Episode] = {}

    def episode_ids(self) -> list[int]:
        return self.source.episode_ids()

    def __len__(self) -> int:
        return len(self.source)

    def default_tracker(self):
        return self.source.default_tracker()

    def load(self, episode_id: int) -> Episode:
        if episode_id in self.episodes:
            return self.episodes[episode_id]
        ep = self.source.load(episode_id)
        self.episodes[episode_id] = Episode(ep.episode_id, ep.data, ep.fps, ep.name, track_frames=ep.data[K.PIXELS],
                                            info=ep.info)
        return ep

    def num_frames(self, episode_id: int) -> int:
        return self.source.num_frames(episode_id)

    @property
    def tasks(self) -> list[str]:
        return self.source.tasks

    def episode_task(self, episode_id: int) -> str | None:
        return self.source.episode_task(episode_id)

    def task_index_map(self, task_names: Sequence[str]) -> dict[int, int]:
        return self.source.task_index_map(task_names)

    @property
    def action_dim(self) -> int | None:
        return self.source.action_dim

    @property
    def state_dim(self) -> int:
        return self.source.state_dim

    @property
    def camera_keys(self) -> Sequence[str]:
        return self.source.camera_keys

    @property
    def description(self) -> str:
        return self.source.description

    def close(self) -> None:
        """Release the wrapped source's simulator and renderers; the kept episodes stay readable."""
        self.source.close()

"""From episode sources to train-ready data in one call: :func:`make_train_data`.

A training run needs, from its sources: the tracks of every window (cached on disk), the frames once in a
:class:`~jopat_rl.data.buffers.FrameStore`, the windows in torchrl replay buffers (demonstrations and
action-free video apart, so a stage can sample either or a mix), the actions and states the model's
normalisers are fitted on, the task strings its ``task_index`` entries name, and the action and state
widths the model must be built with. :func:`make_train_data` does that for a list of
:class:`DataPart` s, each one source (any :class:`~jopat_rl.data.source.EpisodeSource`) with its track
cache folder, and returns a :class:`TrainData`; the model config is then built once from the user's
settings and these data facts.

Why our own code: the pieces are torchrl's (``TensorDictReplayBuffer`` over ``LazyMemmapStorage``,
``ReplayBufferEnsemble``); what JOPAT adds is the order they must run in (tracks before windows, one frame
store sized for every part, stats from the windows that were kept).

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.data import EpisodeListSource, WindowSpec
    >>> frames = torch.randint(0, 255, (24, 3, 32, 32), dtype=torch.uint8)
    >>> src = EpisodeListSource([TensorDict({"pixels": frames, "action": torch.randn(24, 4)}, [24])])
    >>> work = tempfile.mkdtemp()
    >>> data = make_train_data([DataPart(src, f"{work}/tracks")], WindowSpec.from_config(JOPATConfig.tiny()),
    ...                        grid_size=5, work_dir=work, batch_size=4, progress=False)
    >>> data.action_dim, data.demo_actions.shape, data.sampler("demo")()["action_chunk"].shape
    (4, torch.Size([437, 4]), torch.Size([4, 19, 4]))
"""
from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import torch

from jopat_rl import keys as K
from jopat_rl.data.source import EpisodeSource
from jopat_rl.data.windows import WindowSpec

__all__ = ["TrainData", "DataPart", "make_train_data", "task_names_for", "run_scratch"]


@dataclass
class TrainData:
    """Replay buffers and data facts of one data build (:func:`make_train_data`).

    ``demo_actions`` / ``demo_states`` are what ``model.action_norm.fit`` / ``model.state_norm.fit`` consume;
    ``action_dim`` is the width of the windows' ``action_chunk`` (``None``: the data cannot tell), ``state_dim``
    the width of their ``state`` (0: none), ``task_names`` the strings their ``task_index`` indexes (``None``:
    the windows carry no task index). ``info`` is a JSON-able report of the build."""

    demo: object | None
    video: object | None
    demo_actions: torch.Tensor | None  # every demo action [n, A] the normaliser is fitted on
    store: object | None
    info: dict = field(default_factory=dict)
    demo_states: torch.Tensor | None = None  # the demo windows' anchor states [n, S], for the state normaliser
    action_dim: int | None = None
    state_dim: int = 0
    task_names: list[str] | None = None
    spec: WindowSpec | None = None  # the windows' spec, which the loss checks against its model (JOPATLoss)

    def __post_init__(self):
        if self.action_dim is None and self.demo_actions is not None:
            self.action_dim = int(self.demo_actions.shape[-1])

    def sampler(self, kind: str, demo_fraction: float = 1.0, batch_size: int | None = None):
        """``sample()`` callable: ``"video"`` (pretraining), ``"demo"``, or ``"mixed"`` (finetuning)."""
        from jopat_rl.data.buffers import mixed_buffer

        if kind == "video":
            if self.video is None:
                raise ValueError("no action-free video was built (data.video_tasks is empty)")
            return self.video.sample
        if self.demo is None:
            raise ValueError("no demonstrations were built (data.num_demos = 0)")
        if kind == "demo" or demo_fraction >= 1.0 or self.video is None:
            return self.demo.sample
        rb = mixed_buffer(self.demo, self.video, demo_fraction, batch_size=batch_size or self.demo.batch_size)
        return rb.sample


@dataclass
class DataPart:
    """One source's share of the training data.

    Args:
        source: the episodes, or a callable that opens them (a simulator source is opened only when its
            part is built, and closed right after).
        cache_dir: its track cache folder (reused by later runs; a cache for another key is rebuilt).
        action_free: drop the actions (the windows go to the video buffer).
        task_index: the ``task_index`` of its windows: one int, or ``{episode_id: int}``; ``None``: none.
        tracker: the tracker (``None``: ``source.default_tracker()``); ``key``: its cache key, when known.
        num_frames: the frames it adds to the frame store (``None``: counted from the source, per camera).
        stats: where ``demo_actions`` come from: ``"episodes"`` (every recorded action, once) or
            ``"windows"`` (the kept windows' action chunks).
        label: report fields (e.g. ``{"kind": "demo", "task": ...}``) that open its entry in ``info["groups"]``;
            ``describe(source)`` adds fields read from the source once it is built (e.g. expert successes).
    """

    source: EpisodeSource | Callable[[], EpisodeSource]
    cache_dir: str | os.PathLike
    action_free: bool = False
    task_index: int | Mapping[int, int] | None = None
    tracker: object | None = None
    key: dict | None = None
    num_frames: int | None = None
    stats: str = "windows"
    label: dict = field(default_factory=dict)
    describe: Callable[[EpisodeSource], dict] | None = None


def task_names_for(data_tasks: Sequence[str], given: Sequence[str] | None = None, infer: bool = True) -> list[str] | None:
    """The task strings the windows' ``task_index`` will index: ``given`` (a task-conditioned model's
    ``task_names``), else, with ``infer``, the data's own distinct tasks when there are two or more, else
    ``None`` (no task index).

    >>> task_names_for(["a", "b"]), task_names_for(["a"]), task_names_for(["a", "b"], ["b", "a"])
    (['a', 'b'], None, ['b', 'a'])
    """
    if given:
        return list(given)
    tasks = list(dict.fromkeys(data_tasks))
    return tasks if infer and len(tasks) > 1 else None


def run_scratch(work_dir: str | os.PathLike) -> Path:
    """A fresh folder for this run's replay-buffer memmaps under ``work_dir/scratch``: runs may share
    ``work_dir`` (and its track caches), never their buffers.

    The folder (``run-<pid>-<random>``) is deleted when this process ends; a killed run's, whose owner pid
    is gone, is swept by the next call (:func:`jopat_rl.atomic.sweep_stale_temps`), a live run's is kept."""
    import atexit
    import shutil
    from functools import partial

    from jopat_rl.atomic import sweep_stale_temps, temp_owner

    root = Path(work_dir) / "scratch"
    root.mkdir(parents=True, exist_ok=True)
    sweep_stale_temps(root, "run-*", owner=partial(temp_owner, field=1))
    scratch = Path(tempfile.mkdtemp(prefix=f"run-{os.getpid()}-", dir=root))
    atexit.register(shutil.rmtree, scratch, ignore_errors=True)
    return scratch


def _store_frames(part: DataPart) -> int:
    if part.num_frames is not None:
        return int(part.num_frames)
    src = part.source
    return sum(src.num_frames(e) for e in src.episode_ids()) * max(1, len(src.camera_keys))


def _build_part(part: DataPart, store, spec: WindowSpec, grid_size: int, action_dim: int | None, progress: bool):
    """``(samples, actions, states, report, action_dim, state_dim)`` of one part; its source is closed after."""
    from jopat_rl.data import track_cache
    from jopat_rl.data.buffers import samples_from_source

    t0 = time.perf_counter()
    src = part.source() if callable(part.source) and not isinstance(part.source, EpisodeSource) else part.source
    # looked up at call time, so a test may stand in for the extraction
    stats = track_cache.extract_tracks(src, part.cache_dir, part.tracker, spec=spec, grid_size=grid_size,
                                       progress=progress, key=part.key)
    width = action_dim if action_dim is not None else src.action_dim
    samples = samples_from_source(src, track_cache.TrackCache(part.cache_dir), store, spec, action_dim=width,
                                  action_free=part.action_free, task_index=part.task_index)
    actions = states = None
    if not part.action_free:
        if part.stats == "episodes":  # a MemoSource serves these from memory
            actions = [src.load(e).data[K.ACTION] for e in src.episode_ids()]
        else:
            actions = [samples[K.ACTION_CHUNK].reshape(-1, width)]
        states = samples[K.STATE] if K.STATE in samples.keys() else None
    src.close()  # a simulator or replay env, no longer needed once the frames are stored
    report = {**part.label, "episodes": len(src), "windows": int(samples.batch_size[0]),
              **(part.describe(src) if part.describe is not None else {}), "tracks": stats,
              "seconds": round(time.perf_counter() - t0, 1)}
    return samples, actions, states, report, width, src.state_dim


def make_train_data(parts: Sequence[DataPart], spec: WindowSpec, *, grid_size: int, work_dir: str | os.PathLike,
                    batch_size: int, action_dim: int | None = None, task_names: Sequence[str] | None = None,
                    progress: bool = True) -> TrainData:
    """Tracks, frames, replay buffers and statistics of ``parts``, cut into the windows of ``spec``
    (``WindowSpec.from_config(model_cfg)``) with a ``grid_size`` x ``grid_size`` query grid.

    Every part's frames go to one frame store under ``work_dir/scratch``; its windows to the demo buffer,
    or to the video buffer for an action-free part, in part order. ``action_dim`` is the width of the
    windows' ``action_chunk`` (``None``: each source's own; an action-free source needs it). ``task_names``
    are the strings the parts' ``task_index`` index (:func:`task_names_for`), reported on the result.
    ``info`` holds ``groups`` (one report per part), ``demo_windows``, ``video_windows`` and ``frames``."""
    from jopat_rl.data.buffers import FrameStore, window_buffer

    scratch = run_scratch(work_dir)
    store = FrameStore(max(sum(_store_frames(p) for p in parts), 1), scratch_dir=scratch / "frames")
    samples: dict[str, list] = {"demo": [], "video": []}
    actions, states, groups, widths, state_dim = [], [], [], [], 0
    for part in parts:
        s, a, st, report, width, sd = _build_part(part, store, spec, grid_size, action_dim, progress)
        samples["video" if part.action_free else "demo"].append(s)
        actions += a or []
        states += [st] if st is not None else []
        groups.append(report)
        widths.append(width)
        state_dim = max(state_dim, int(sd))

    def buffer(kind):
        if not samples[kind]:
            return None
        return window_buffer(torch.cat(samples[kind]), store, scratch_dir=scratch / kind, batch_size=batch_size)

    info = {"groups": groups, "demo_windows": sum(int(p.batch_size[0]) for p in samples["demo"]),
            "video_windows": sum(int(p.batch_size[0]) for p in samples["video"]), "frames": store.size}
    return TrainData(buffer("demo"), buffer("video"), torch.cat(actions) if actions else None, store, info,
                     torch.cat(states) if states else None, action_dim=widths[0] if widths else action_dim,
                     state_dim=state_dim, task_names=None if task_names is None else list(task_names), spec=spec)

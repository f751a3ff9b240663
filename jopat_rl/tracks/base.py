"""One interface for every point tracker in jopat-rl.

Coordinate convention (all trackers, the cache, the windows and the loss):

* pixel coordinates are ``(x, y)`` = (column, row) with the **centre of pixel (i, j) at the
  integer point (i, j)** (OpenCV and CoTracker use the same convention), so a point is inside
  a ``W x H`` frame iff ``-0.5 <= x < W - 0.5`` and ``-0.5 <= y < H - 0.5``;
* ``frames`` are uint8 ``[T, 3, H, W]`` (torch) or ``[T, H, W, 3]`` (numpy) RGB;
* ``queries`` are float ``[N, 2]`` pixel ``(x, y)`` on ``frames[0]`` (the reference frame ``o_t``);
* the result holds ``tracks`` float32 ``[T, N, 2]`` and ``visibility`` bool ``[T, N]`` for all
  ``T`` frames, ``tracks[0] == queries``. The window code keeps ``tracks[1:]`` (``t+1..t+H_p``).

Example:
    >>> import torch
    >>> from jopat_rl.tracks.base import TrackResult
    >>> r = TrackResult(torch.zeros(3, 5, 2), torch.ones(3, 5, dtype=torch.bool))
    >>> r.tracks.shape, r.visibility.dtype
    (torch.Size([3, 5, 2]), torch.bool)
"""
from __future__ import annotations

import abc
import json
from dataclasses import dataclass

import numpy as np
import torch

from jopat_rl.hashing import is_jsonable

__all__ = ["TrackResult", "PointTracker", "as_hwc_uint8", "check_queries", "in_frame", "tracker_cache_key"]


@dataclass
class TrackResult:
    """``tracks`` float32 ``[T, N, 2]`` pixel (x, y); ``visibility`` bool ``[T, N]``."""

    tracks: torch.Tensor
    visibility: torch.Tensor

    def __post_init__(self):
        t = torch.as_tensor(self.tracks, dtype=torch.float32)
        v = torch.as_tensor(self.visibility).bool()
        if t.ndim != 3 or t.shape[-1] != 2:
            raise ValueError(f"tracks: expected shape [T, N, 2], got {tuple(t.shape)}")
        if v.shape != t.shape[:2]:
            raise ValueError(f"visibility: expected shape {tuple(t.shape[:2])} ([T, N]), got {tuple(v.shape)}")
        self.tracks, self.visibility = t, v


def as_hwc_uint8(frames) -> np.ndarray:
    """Return frames as a contiguous uint8 numpy array ``[T, H, W, 3]``.

    Accepts torch/numpy ``[T, 3, H, W]`` or ``[T, H, W, 3]`` uint8.

    >>> as_hwc_uint8(torch.zeros(2, 3, 4, 5, dtype=torch.uint8)).shape
    (2, 4, 5, 3)
    """
    a = frames.detach().cpu().numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
    if a.ndim != 4 or (a.shape[1] != 3 and a.shape[-1] != 3):
        raise ValueError(f"frames: expected shape [T, 3, H, W] or [T, H, W, 3], got {tuple(a.shape)}")
    if a.dtype != np.uint8:
        raise ValueError(f"frames: expected dtype uint8, got {a.dtype}")
    if a.shape[-1] != 3:
        a = a.transpose(0, 2, 3, 1)
    return np.ascontiguousarray(a)


def check_queries(queries) -> np.ndarray:
    """Return queries as float32 numpy ``[N, 2]``; raise naming the shape otherwise."""
    q = queries.detach().cpu().numpy() if isinstance(queries, torch.Tensor) else np.asarray(queries)
    if q.ndim != 2 or q.shape[1] != 2:
        raise ValueError(f"queries: expected shape [N, 2] (x, y), got {tuple(q.shape)}")
    return q.astype(np.float32)


def in_frame(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """True where ``xy[..., :2]`` lies inside a ``width x height`` frame (integer pixel centres)."""
    x, y = xy[..., 0], xy[..., 1]
    return (x >= -0.5) & (x < width - 0.5) & (y >= -0.5) & (y < height - 0.5)


class PointTracker(abc.ABC):
    """Track query points from the reference frame ``frames[0]`` through ``frames[1:]``.

    Subclasses implement :meth:`track`. The simulator tracker takes physics states in place
    of frames (see :class:`~jopat_rl.tracks.sim_ground_truth.SimGroundTruthTracker`).
    """

    name: str = "tracker"

    @abc.abstractmethod
    def track(self, frames, queries) -> TrackResult:
        """Return :class:`TrackResult` with ``tracks [T, N, 2]`` and ``visibility [T, N]``."""

    def __call__(self, frames, queries) -> TrackResult:
        return self.track(frames, queries)

    def cache_key(self) -> dict:
        """What determines this tracker's output, for the track cache's key (JSON-able).

        The default is the class, ``name`` and every JSON-able attribute (thresholds, window sizes);
        attributes that are not (a simulator, a module) are left out, so a tracker whose output
        depends on one overrides this (see :meth:`CoTrackerTracker.cache_key
        <jopat_rl.tracks.cotracker.CoTrackerTracker.cache_key>`).
        """
        params = {k: v for k, v in sorted(vars(self).items()) if not k.startswith("_") and is_jsonable(v)}
        return {"class": f"{type(self).__module__}.{type(self).__qualname__}", "name": self.name,
                "params": json.loads(json.dumps(params))}


def tracker_cache_key(tracker) -> dict:
    """:meth:`PointTracker.cache_key`, or the class and ``name`` of a plain callable tracker.

    >>> tracker_cache_key(lambda frames, queries: None)["class"]
    'jopat_rl.tracks.base.<lambda>'
    """
    if hasattr(tracker, "cache_key"):
        return tracker.cache_key()
    mod = getattr(tracker, "__module__", type(tracker).__module__)
    return {"class": f"{mod}.{getattr(tracker, '__qualname__', type(tracker).__qualname__)}",
            "name": getattr(tracker, "name", None)}

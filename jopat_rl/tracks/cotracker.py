"""CoTracker3 adapter: local checkpoint + local code, never a download. Optional.

Contract of the wrapped model (CoTracker3 offline predictor, ``cotracker.predictor.CoTrackerPredictor``)::

    model(video, queries=queries) -> (pred_tracks, pred_visibility)
    video           float [B, T, 3, H, W], values 0..255
    queries         float [B, N, 3], rows (t, x, y): query frame index and pixel position
    pred_tracks     float [B, T, N, 2] pixel (x, y)
    pred_visibility bool/float [B, T, N]

The adapter feeds ``frames`` as one video (B = 1) with every query at ``t = 0`` (the reference
frame ``o_t``) and returns a :class:`~jopat_rl.tracks.base.TrackResult`. Float visibility is
thresholded at ``visibility_threshold``.

What is exercised in tests: only the adapter around a tiny stand-in module (input contract:
dtype, range, shapes, query layout; output conversion; loading through ``code_path`` +
``checkpoint``). The real CoTracker3 code and weights were **not** available and were not run.

Example (stand-in model that keeps points still)::

    >>> import torch
    >>> class Still(torch.nn.Module):
    ...     def forward(self, video, queries):
    ...         B, T = video.shape[:2]
    ...         return queries[:, None, :, 1:].expand(B, T, -1, 2), torch.ones(B, T, queries.shape[1], dtype=torch.bool)
    >>> r = CoTrackerTracker(model=Still()).track(torch.zeros(4, 3, 8, 8, dtype=torch.uint8), torch.tensor([[2.0, 3.0]]))
    >>> r.tracks.shape, r.tracks[-1].tolist()
    (torch.Size([4, 1, 2]), [[2.0, 3.0]])
"""
from __future__ import annotations

import importlib
import os
import sys

import torch

from jopat_rl.tracks.base import PointTracker, TrackResult, as_hwc_uint8, check_queries

__all__ = ["CoTrackerTracker"]


class CoTrackerTracker(PointTracker):
    """CoTracker3 from ``code_path`` (a checkout of facebookresearch/co-tracker) and ``checkpoint``.

    Args:
        checkpoint: path to a local ``.pth`` (e.g. ``scaled_offline.pth``).
        code_path: folder that contains the ``cotracker`` package; prepended to ``sys.path``.
        model: an already-built module with the contract above (skips loading).
        predictor: ``"module.path:ClassName"`` built as ``Class(checkpoint=checkpoint)``.
        device: torch device for inference.
    """

    name = "cotracker3"

    def __init__(self, checkpoint: str | os.PathLike | None = None, code_path: str | os.PathLike | None = None,
                 model: torch.nn.Module | None = None, predictor: str = "cotracker.predictor:CoTrackerPredictor",
                 device: str | torch.device = "cpu", visibility_threshold: float = 0.5):
        if model is None:
            if checkpoint is None or not os.path.isfile(checkpoint):
                raise FileNotFoundError(f"checkpoint: expected a local file, got {checkpoint!r} (no downloads)")
            if code_path is None or not os.path.isdir(code_path):
                raise FileNotFoundError(f"code_path: expected a local folder with the cotracker package, got {code_path!r}")
            if str(code_path) not in sys.path:
                sys.path.insert(0, str(code_path))
            mod_name, _, cls_name = predictor.partition(":")
            model = getattr(importlib.import_module(mod_name), cls_name)(checkpoint=str(checkpoint))
        self.model = model.to(device).eval()
        self.device, self.visibility_threshold = torch.device(device), visibility_threshold

    @torch.no_grad()
    def track(self, frames, queries) -> TrackResult:
        video = torch.from_numpy(as_hwc_uint8(frames)).permute(0, 3, 1, 2).float()[None].to(self.device)  # 0..255
        q = torch.from_numpy(check_queries(queries))
        qs = torch.cat([torch.zeros(len(q), 1), q], -1)[None].to(self.device)  # (t=0, x, y)
        tracks, vis = self.model(video, queries=qs)
        T, N = video.shape[1], q.shape[0]
        if tuple(tracks.shape) != (1, T, N, 2) or tuple(vis.shape) != (1, T, N):
            raise ValueError(f"cotracker output: expected tracks [1, {T}, {N}, 2] and visibility [1, {T}, {N}], "
                             f"got {tuple(tracks.shape)} and {tuple(vis.shape)}")
        vis = vis if vis.dtype == torch.bool else vis > self.visibility_threshold
        return TrackResult(tracks[0].float().cpu(), vis[0].cpu())

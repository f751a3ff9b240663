"""TAP-Vid point-tracking metrics (Doersch et al. 2022), our own implementation.

For predicted ``(P, V̂)`` and ground-truth ``(G, V)`` tracks ``[T, N, 2]`` / ``[T, N]`` (optionally
with a leading batch dim of videos) and an evaluation mask ``M`` (frames to score; the query
frame should be excluded, which JOPAT windows do by construction since tracks start at ``t+1``):

* ``position_accuracy_{d}`` = fraction of GT-visible, evaluated points with ``||P-G|| < d``,
  for ``d`` in 1, 2, 4, 8, 16 px; ``average_position_accuracy`` (< δ^x_avg) is their mean;
* ``occlusion_accuracy`` = fraction of evaluated points with ``V̂ == V``;
* ``jaccard_{d}`` = TP / (TP + FP + FN) with TP = V & V̂ & within d, FN = V & not TP,
  FP = V̂ & not TP (predicted visible but GT occluded or too far); ``average_jaccard`` their mean.

Each metric is computed per video and then averaged over videos, as in TAP-Vid. TAP-Vid scores
at 256x256; pass ``scale=256 / W`` to rescale coordinates first (default: native pixels).

Example:
    >>> import torch
    >>> gt = torch.zeros(2, 1, 2); pred = gt.clone(); pred[1, 0, 0] = 3.0
    >>> vis = torch.ones(2, 1, dtype=torch.bool)
    >>> m = tapvid_metrics(pred, vis, gt, vis)
    >>> m["position_accuracy_1"], m["position_accuracy_4"], m["occlusion_accuracy"]
    (0.5, 1.0, 1.0)
"""
from __future__ import annotations

import torch

__all__ = ["tapvid_metrics", "THRESHOLDS"]

THRESHOLDS = (1, 2, 4, 8, 16)


def tapvid_metrics(pred_tracks, pred_visibility, gt_tracks, gt_visibility, mask=None,
                   thresholds=THRESHOLDS, scale: float = 1.0) -> dict[str, float]:
    """Return TAP-Vid metrics as floats (see module docstring). Shapes ``[(B,) T, N, 2]``/``[(B,) T, N]``;
    ``mask`` broadcastable to ``[(B,) T, N]`` (e.g. a track_mask ``[(B,) T, 1]``)."""
    pt, gt = torch.as_tensor(pred_tracks).float(), torch.as_tensor(gt_tracks).float()
    pv, gv = torch.as_tensor(pred_visibility).bool(), torch.as_tensor(gt_visibility).bool()
    if pt.shape != gt.shape or pt.shape[-1] != 2:
        raise ValueError(f"tracks: expected pred and gt of the same shape [(B,) T, N, 2], got {tuple(pt.shape)} "
                         f"and {tuple(gt.shape)}")
    if pv.shape != pt.shape[:-1] or gv.shape != pt.shape[:-1]:
        raise ValueError(f"visibility: expected shape {tuple(pt.shape[:-1])}, got {tuple(pv.shape)} and {tuple(gv.shape)}")
    if pt.ndim == 3:
        pt, gt, pv, gv = pt[None], gt[None], pv[None], gv[None]
        mask = None if mask is None else torch.as_tensor(mask)[None]
    m = torch.ones_like(gv) if mask is None else torch.as_tensor(mask).bool().expand_as(gv)
    dist = (pt - gt).norm(dim=-1) * scale
    dims = (1, 2)
    out: dict[str, torch.Tensor] = {}
    out["occlusion_accuracy"] = ((pv == gv) & m).sum(dims) / m.sum(dims).clamp_min(1)
    accs, jacs = [], []
    for d in thresholds:
        within = dist < d
        acc = (within & gv & m).sum(dims) / (gv & m).sum(dims).clamp_min(1)
        tp = (within & gv & pv & m).sum(dims)
        fn = (gv & m).sum(dims) - tp
        fp = (pv & m).sum(dims) - tp
        jac = tp / (tp + fn + fp).clamp_min(1)
        out[f"position_accuracy_{d}"], out[f"jaccard_{d}"] = acc, jac
        accs.append(acc)
        jacs.append(jac)
    out["average_position_accuracy"] = torch.stack(accs).mean(0)
    out["average_jaccard"] = torch.stack(jacs).mean(0)
    return {k: float(v.double().mean()) for k, v in out.items()}

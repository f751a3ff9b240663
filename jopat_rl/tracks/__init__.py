"""Point trackers (simulator ground truth, Lucas-Kanade, CoTracker3), query grids, metrics, caches."""

from jopat_rl.tracks.base import PointTracker, TrackResult
from jopat_rl.tracks.cache import TrackCache, extract_tracks, merge_caches
from jopat_rl.tracks.cotracker import CoTrackerTracker
from jopat_rl.tracks.grid import query_grid
from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker
from jopat_rl.tracks.metrics import tapvid_metrics
from jopat_rl.tracks.sim_ground_truth import SimGroundTruthTracker

__all__ = [
    "PointTracker",
    "TrackResult",
    "TrackCache",
    "extract_tracks",
    "merge_caches",
    "CoTrackerTracker",
    "query_grid",
    "LucasKanadeTracker",
    "tapvid_metrics",
    "SimGroundTruthTracker",
]

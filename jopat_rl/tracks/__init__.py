"""Point trackers (simulator ground truth, Lucas-Kanade, CoTracker3), query grids and TAP-Vid metrics.

The per-window track cache that runs these trackers over a data source is
:mod:`jopat_rl.data.track_cache`; this package imports nothing from :mod:`jopat_rl.data`.
"""

from jopat_rl.tracks.base import PointTracker, TrackResult
from jopat_rl.tracks.cotracker import CoTrackerTracker
from jopat_rl.tracks.grid import query_grid
from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker
from jopat_rl.tracks.metrics import tapvid_metrics
from jopat_rl.tracks.sim_ground_truth import SimGroundTruthTracker

__all__ = [
    "PointTracker",
    "TrackResult",
    "CoTrackerTracker",
    "query_grid",
    "LucasKanadeTracker",
    "tapvid_metrics",
    "SimGroundTruthTracker",
]

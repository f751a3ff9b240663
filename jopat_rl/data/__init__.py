"""Training data: sources, the data builder, windows, replay buffers, track and latent caches, synthetic batches."""

from jopat_rl.data.buffers import FrameStore, mixed_buffer, window_buffer
from jopat_rl.data.builder import DataPart, TrainData, make_train_data, task_names_for
from jopat_rl.data.latent_cache import LatentCache, attach_latent_cache, build_latent_cache
from jopat_rl.data.source import EpisodeSource
from jopat_rl.data.sources import EpisodeListSource, LeRobotSource, MemoSource, MetaWorldExpertSource, VideoFolderSource
from jopat_rl.data.synthetic import make_synthetic_batch
from jopat_rl.data.track_cache import TrackCache, extract_tracks, merge_caches
from jopat_rl.data.windows import WindowSpec, build_window_samples, compute_window_tracks, window_indices

__all__ = [
    "FrameStore",
    "mixed_buffer",
    "window_buffer",
    "DataPart",
    "TrainData",
    "make_train_data",
    "task_names_for",
    "LatentCache",
    "attach_latent_cache",
    "build_latent_cache",
    "EpisodeSource",
    "EpisodeListSource",
    "LeRobotSource",
    "MemoSource",
    "MetaWorldExpertSource",
    "VideoFolderSource",
    "make_synthetic_batch",
    "TrackCache",
    "extract_tracks",
    "merge_caches",
    "WindowSpec",
    "build_window_samples",
    "compute_window_tracks",
    "window_indices",
]

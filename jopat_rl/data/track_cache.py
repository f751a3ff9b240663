"""On-disk track cache: one TensorDict memmap per episode, atomic writes, resume, sharding.

Layout under ``root``::

    episode_000012/            # finished episode (TensorDict.memmap): tracks computed once
        windows/tracks         # float32 [n_anchors, H_p, N, 2]
        windows/visibility     # bool    [n_anchors, H_p, N]
        windows/track_mask     # bool    [n_anchors, H_p]
        windows/step           # int64   [n_anchors]
        queries                # float32 [N, 2]
        meta.json              # tensordict's own metadata
    skipped_000013.json        # episode shorter than a window (logged, never retried)
    .tmp-episode_000014-<pid>-<hex>/   # in progress (or left by a killed run; removed on rerun)
    cache_key.json             # everything the tracks depend on (see "Cache key" below)

Cache key: ``cache_key.json`` records everything that determines the tracks (:func:`track_cache_key`):

* the source: its kind, root, camera(s), frame size and a fingerprint of its content
  (:func:`source_fingerprint`: for a LeRobot dataset the bytes of ``meta/info.json``, the tasks and
  the episode index files plus the size of every data/video file; for a video folder each file's
  name, size and a hash of its first and last MiB; for an in-memory source the frames themselves);
* the tracker and its parameters (:func:`~jopat_rl.tracks.base.tracker_cache_key`: class, name,
  thresholds, window sizes, the checkpoint's SHA-256);
* the query grid (size, margin) and the window spec.

:func:`extract_tracks` compares it with the key of the request: a cache written for another key (or
before caches were keyed) is **rebuilt** (``on_mismatch="rebuild"``, the default, logging which fields
differ) or **refused** (``on_mismatch="error"``, :class:`CacheKeyMismatchError`); it is never reused.
The rebuild first moves the key and then the old entries into a ``.tmp-stale-*`` folder, so a run
killed half-way leaves a cache without a key, which the next run rebuilds again.

Atomicity: an episode is written into a fresh ``.tmp-*`` folder in ``root`` and published with
one ``os.rename`` to ``episode_XXXXXX``; a reader therefore sees either nothing or a complete
entry, and a killed run leaves only a ``.tmp-*`` folder that the next run deletes (when its pid
is gone). If two writers race on one episode the second rename fails and its temp copy is
dropped, so an episode never appears twice. Resume = skip episodes whose entry exists.

Sharding: ``shard=i/n`` processes the episodes with ``episode_id % n == i`` (deterministic, by
episode id, independent of timing). Shards may write into the same ``root`` (disjoint names) or
into separate roots merged with :func:`merge_caches`.

Command line (progress bar on stderr)::

    python -m jopat_rl.data.track_cache --source video_folder:/data/videos --fps 10 --size 224 \\
        --cache /data/track_cache --shard 0/2

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.data.sources import EpisodeListSource
    >>> from jopat_rl.data.windows import WindowSpec
    >>> eps = [TensorDict({"pixels": torch.randint(0, 255, (6, 3, 32, 32), dtype=torch.uint8)}, [6])]
    >>> root = tempfile.mkdtemp()
    >>> spec = WindowSpec.from_config(JOPATConfig.tiny())
    >>> stats = extract_tracks(EpisodeListSource(eps), root, spec=spec, grid_size=5, progress=False)
    >>> stats["computed"], TrackCache(root).read(0)["windows", "tracks"].shape
    (1, torch.Size([5, 19, 25, 2]))
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
import uuid
from pathlib import Path

import torch
from tensordict import TensorDict

from jopat_rl.atomic import atomic_write_text, sweep_stale_temps
from jopat_rl.config import JOPATConfig
from jopat_rl.data.safe_memmap import check_tensor_memmap, load_tensor_memmap
from jopat_rl.data.track_cache_key import (  # noqa: F401  (re-exported: the cache's key is part of its API)
    _key_diff,
    key_digest,
    recipe_cache_dir,
    recipe_source_name,
    source_fingerprint,
    track_cache_key,
)
from jopat_rl.data.windows import ShortEpisodeError, WindowSpec, anchor_steps, compute_window_tracks
from jopat_rl.tracks.grid import query_grid

__all__ = ["TrackCache", "extract_tracks", "merge_caches", "parse_shard", "main", "CacheKeyMismatchError",
           "make_tracker", "track_cache_key", "recipe_source_name", "source_fingerprint", "key_digest", "CACHE_KEY_FILE"]

CACHE_KEY_FILE = "cache_key.json"


class CacheKeyMismatchError(ValueError):
    """A track cache was written for another source, camera, tracker, grid or window spec."""


log = logging.getLogger(__name__)


def parse_shard(shard: str | tuple[int, int] | None) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``; ``None`` -> ``(0, 1)``."""
    if shard is None:
        return 0, 1
    if isinstance(shard, str):
        try:
            i, n = (int(x) for x in shard.split("/"))
        except ValueError:
            raise ValueError(f"shard: expected 'i/n' like '0/2', got {shard!r}") from None
    else:
        i, n = shard
    if not 0 <= i < n:
        raise ValueError(f"shard: expected 0 <= i < n, got {i}/{n}")
    return i, n


class TrackCache:
    """A folder of per-episode track entries (see module docstring)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def entry(self, episode_id: int) -> Path:
        return self.root / f"episode_{int(episode_id):06d}"

    def skip_marker(self, episode_id: int) -> Path:
        return self.root / f"skipped_{int(episode_id):06d}.json"

    def is_done(self, episode_id: int) -> bool:
        return self.entry(episode_id).is_dir() or self.skip_marker(episode_id).exists()

    def episodes(self) -> list[int]:
        """Ids of the finished (not skipped) episodes, sorted."""
        return sorted(int(p.name.split("_")[1]) for p in self.root.glob("episode_*") if p.is_dir())

    def skipped(self) -> list[int]:
        return sorted(int(p.stem.split("_")[1]) for p in self.root.glob("skipped_*.json"))

    def read(self, episode_id: int) -> TensorDict:
        path = self.entry(episode_id)
        if not path.is_dir():
            raise KeyError(f"episode {episode_id}: no track cache entry at {path}")
        return load_tensor_memmap(path)  # refuses pickled or non-tensor content before tensordict reads it

    def clean_stale(self) -> int:
        """Delete ``.tmp-*`` folders left by dead writers; return how many."""
        return sweep_stale_temps(self.root)

    def write(self, episode_id: int, td: TensorDict) -> bool:
        """Atomically publish ``td`` as the entry of ``episode_id``; False if it already existed."""
        final = self.entry(episode_id)
        tmp = self.root / f".tmp-episode_{int(episode_id):06d}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        td.memmap(prefix=tmp, copy_existing=True)
        for f in tmp.rglob("*"):  # flush file contents before publishing
            if f.is_file():
                with open(f, "rb+") as fh:
                    os.fsync(fh.fileno())
        try:
            os.rename(tmp, final)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
            if final.is_dir():
                return False
            raise
        return True

    def mark_skipped(self, episode_id: int, reason: str) -> None:
        atomic_write_text(self.skip_marker(episode_id), json.dumps({"episode": int(episode_id), "reason": reason}))

    @property
    def key_path(self) -> Path:
        return self.root / CACHE_KEY_FILE

    def key(self) -> dict | None:
        """The stored key, or ``None`` (a new cache, or one written before caches were keyed)."""
        return json.loads(self.key_path.read_text()) if self.key_path.exists() else None

    def _has_entries(self) -> bool:
        return any(self.root.glob("episode_*")) or any(self.root.glob("skipped_*.json"))

    def ensure_key(self, key: dict, on_mismatch: str = "rebuild") -> bool:
        """Make this cache one for ``key``: keep it if its key matches, else rebuild or refuse.

        Returns True when old entries were dropped. ``on_mismatch``: ``"rebuild"`` or ``"error"``.
        """
        if on_mismatch not in ("rebuild", "error"):
            raise ValueError(f"on_mismatch: expected 'rebuild' or 'error', got {on_mismatch!r}")
        old = self.key()
        if old == key:
            return False
        if old is None and not self._has_entries():
            atomic_write_text(self.key_path, json.dumps(key, sort_keys=True, indent=1))
            return False
        why = (f"it differs in {', '.join(_key_diff(old, key)[:8])}" if old is not None
               else f"it has entries but no {CACHE_KEY_FILE} (written before caches were keyed)")
        if on_mismatch == "error":
            raise CacheKeyMismatchError(
                f"track cache {self.root} was written for another source/camera/tracker/grid/window spec: {why}. "
                f"Use another cache folder, delete this one, or rebuild it (on_mismatch='rebuild', "
                f"--on-mismatch rebuild)")
        log.warning("track cache %s: rebuilding, %s", self.root, why)
        self._drop_all()
        atomic_write_text(self.key_path, json.dumps(key, sort_keys=True, indent=1))
        return True

    def _drop_all(self) -> None:
        """Move the key, then every entry, into one ``.tmp-stale-*`` folder and delete it (key first: a
        run killed here leaves entries without a key, which the next run rebuilds)."""
        stale = self.root / f".tmp-stale-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        stale.mkdir()
        for p in [self.key_path] + sorted(self.root.glob("episode_*")) + sorted(self.root.glob("skipped_*.json")):
            if p.exists():
                os.rename(p, stale / p.name)
        shutil.rmtree(stale, ignore_errors=True)


def extract_tracks(source, cache_root: str | os.PathLike, tracker=None, *, spec: WindowSpec,
                   grid_size: int = 25, margin: int | None = None, shard: str | tuple[int, int] | None = None,
                   progress: bool = True, delay_s: float = 0.0, on_mismatch: str = "rebuild",
                   key: dict | None = None) -> dict:
    """Compute and cache tracks for every episode of ``source`` in this shard; resume-safe.

    ``spec`` is the model's windows (:meth:`~jopat_rl.data.windows.WindowSpec.from_config`): its track
    horizon H_p sets the tracked steps per anchor. ``tracker`` defaults to ``source.default_tracker()``.
    Queries are the ``grid_size**2`` grid of
    :func:`~jopat_rl.tracks.grid.query_grid` on each anchor's reference frame. Returns counts
    ``{"computed", "cached", "skipped", "shard", "rebuilt"}``. ``delay_s`` sleeps after each episode
    (throttling). A cache at ``cache_root`` written for another key (:func:`track_cache_key`: source
    content, camera, tracker, grid, window spec) is rebuilt or, with ``on_mismatch="error"``, refused.
    ``key`` is that key when the caller has computed it already (:func:`recipe_cache_dir` needs it too).
    """
    from tqdm.auto import tqdm

    i, n = parse_shard(shard)
    cache = TrackCache(cache_root)
    cache.clean_stale()
    tracker = tracker if tracker is not None else source.default_tracker()
    if key is None:
        key = track_cache_key(source, tracker, spec, grid_size, margin)
    rebuilt = cache.ensure_key(key, on_mismatch)
    ids = [e for e in source.episode_ids() if e % n == i]
    todo = [e for e in ids if not cache.is_done(e)]
    stats = {"computed": 0, "cached": len(ids) - len(todo), "skipped": 0, "shard": f"{i}/{n}", "rebuilt": rebuilt}
    bar = tqdm(todo, desc=f"tracks {tracker.name} shard {i}/{n}", unit="ep", disable=not progress, file=sys.stderr)
    for e in bar:
        ep = source.load(e)
        T = ep.data.batch_size[0]
        try:
            anchors = anchor_steps(T, spec, episode=e)
        except ShortEpisodeError as err:
            log.warning("skipping %s", err)
            cache.mark_skipped(e, str(err))
            stats["skipped"] += 1
            continue
        px = ep.data["pixels"]
        q = query_grid(px.shape[-1], px.shape[-2], grid_size, margin)
        win = compute_window_tracks(ep.track_frames, tracker, q, spec, anchors, episode=e, batched=True)
        td = TensorDict({"windows": win, "queries": q, "num_frames": torch.tensor(T),
                         "episode": torch.tensor(int(e))}, [])
        if cache.write(e, td):
            stats["computed"] += 1
        bar.set_postfix(episode=e, anchors=len(anchors))
        if delay_s:
            time.sleep(delay_s)
    return stats


def merge_caches(dst: str | os.PathLike, *srcs: str | os.PathLike) -> list[int]:
    """Move the entries of shard caches ``srcs`` into ``dst``. An episode present in ``dst`` already
    must hold identical tracks (then the copy is dropped), else ``ValueError``; shard caches written
    for another key than ``dst``'s are refused (:class:`CacheKeyMismatchError`). Returns merged ids."""
    out = TrackCache(dst)
    merged = []
    for s in srcs:
        src = TrackCache(s)
        key = src.key()
        if key is not None:
            if out.key() is None and not out._has_entries():
                atomic_write_text(out.key_path, json.dumps(key, sort_keys=True, indent=1))
            elif out.key() != key:
                raise CacheKeyMismatchError(f"merge_caches: {s} was written for another key than {dst}: it differs "
                                            f"in {', '.join(_key_diff(out.key(), key)[:8]) or CACHE_KEY_FILE}")
        for e in src.episodes():
            if out.entry(e).is_dir():
                a, b = out.read(e), src.read(e)
                if not (a == b).all():
                    raise ValueError(f"episode {e}: conflicting track entries in {dst} and {s}")
                continue
            check_tensor_memmap(src.entry(e))  # a planted entry is refused here, not copied to be read later
            shutil.copytree(src.entry(e), out.root / f".tmp-merge-{os.getpid()}-{e}")
            os.rename(out.root / f".tmp-merge-{os.getpid()}-{e}", out.entry(e))
            merged.append(e)
        for e in src.skipped():
            if not out.skip_marker(e).exists():
                shutil.copy(src.skip_marker(e), out.skip_marker(e))
    return merged


def _source_name(spec: str) -> tuple[str, str]:
    """``(kind, name)`` of a ``--source`` as the recipes name its cache folder (:func:`recipe_cache_dir`)."""
    kind, _, rest = spec.partition(":")
    if kind == "lerobot":
        return kind, recipe_source_name(kind, rest.partition("@")[0])
    if kind in ("video_folder", "libero_hdf5"):
        return kind, recipe_source_name(kind, rest)
    raise ValueError(f"--work-dir: the recipes read track caches of lerobot:..., video_folder:... and libero_hdf5:... "
                     f"sources, "
                     f"not {spec!r}; give --cache instead")


def _make_source(spec: str, size: int | None, fps: float | None, camera_key=None, replay: bool = False):
    kind, _, rest = spec.partition(":")
    wh = (size, size) if size else None
    if kind == "video_folder":
        from jopat_rl.data.sources import VideoFolderSource

        return VideoFolderSource(rest, size=wh, fps=fps)
    if kind == "lerobot":
        from jopat_rl.data.sources import LeRobotSource

        repo, _, root = rest.partition("@")
        cams = camera_key[0] if camera_key and len(camera_key) == 1 else camera_key
        return LeRobotSource(repo, root, size=wh, camera_key=cams)
    if kind == "libero_hdf5":  # as the recipes' data.kind=libero_hdf5 builds it (state does not change tracks)
        from jopat_rl.data.libero_hdf5 import LiberoHDF5Source, libero_hdf5_files

        cams = camera_key[0] if camera_key and len(camera_key) == 1 else (camera_key or "agentview_rgb")
        return LiberoHDF5Source(libero_hdf5_files(rest), camera=cams, size=wh, replay=replay, image_size=size or 224)
    if kind == "metaworld":
        from jopat_rl.data.sources import MetaWorldExpertSource

        task, n, steps = (rest.split(":") + ["2", "40"])[:3]
        return MetaWorldExpertSource(task, int(n), int(steps), size=wh or (224, 224))
    raise ValueError(f"--source: expected video_folder:DIR, lerobot:REPO@ROOT, libero_hdf5:DIR_OR_FILE or "
                     f"metaworld:TASK[:N[:STEPS]], got {spec!r}")


def make_tracker(name: str | None, *, checkpoint=None, repo_dir=None, device="cpu"):
    """A tracker by name: ``None``/``"default"`` (the source's own, returned as ``None``), ``"lk"`` /
    ``"lucas_kanade"``, or ``"cotracker3"`` (needs a local ``checkpoint``; code from ``repo_dir`` or the
    installed ``cotracker`` package; runs on ``device``)."""
    if name in (None, "default"):
        return None
    if name in ("lk", "lucas_kanade"):
        from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

        return LucasKanadeTracker()
    if name == "cotracker3":
        from jopat_rl.tracks.cotracker import CoTrackerTracker

        if checkpoint is None:
            raise ValueError("tracker=cotracker3 needs a local checkpoint: --checkpoint PATH (track-cache command) or "
                             "+data.tracker_checkpoint=PATH (recipes), e.g. scaled_offline.pth from "
                             "huggingface.co/facebook/cotracker3")
        return CoTrackerTracker(checkpoint, repo_dir, device=device)
    raise ValueError(f"tracker: expected default, lk or cotracker3, got {name!r}")


def _cli_config(preset: str, track_horizon: int | None) -> JOPATConfig:
    """The preset, with ``track_horizon`` (and the time padding it needs) when given."""
    cfg = getattr(JOPATConfig, preset)()
    if track_horizon is None:
        return cfg
    return cfg.replace(track_horizon=track_horizon, track_time_padding=-track_horizon % cfg.track_patch[0])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description="Extract and cache JOPAT point tracks per episode.")
    p.add_argument("--source", required=True)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--cache", help="the cache folder")
    where.add_argument("--work-dir", help="the recipes' work_dir: the cache goes to the folder a recipe with the same "
                                          "data, cameras, --size, grid and tracker reads (recipe_cache_dir)")
    p.add_argument("--camera-key", nargs="+", default=None,
                   help="lerobot, libero_hdf5: the camera key(s), as the recipe's data.camera_key (the first is "
                        "tracked)")
    p.add_argument("--replay", action="store_true",
                   help="libero_hdf5: replay the recorded states in LIBERO (exact simulator tracks at --size), as "
                        "the recipe's data.replay=true")
    p.add_argument("--shard", default="0/1")
    p.add_argument("--tracker", default="default", choices=["default", "lk", "cotracker3"],
                   help="default: the source's own (Lucas-Kanade for video, simulator ground truth for Meta-World)")
    p.add_argument("--checkpoint", default=None, help="cotracker3: local checkpoint (e.g. scaled_offline.pth)")
    p.add_argument("--repo-dir", default=None, help="cotracker3: local checkout of facebookresearch/co-tracker "
                                                     "(default: the installed cotracker package)")
    p.add_argument("--device", default="cpu", help="cotracker3: the device it runs on")
    p.add_argument("--on-mismatch", default="rebuild", choices=["rebuild", "error"],
                   help="a --cache written for another source/camera/tracker/grid/window spec is rebuilt or refused")
    p.add_argument("--size", type=int, default=None)
    p.add_argument("--fps", type=float, default=None)
    p.add_argument("--preset", default="paper_architecture", choices=("paper_architecture", "paper", "tiny"),
                   help="JOPATConfig preset whose windows (track horizon) and query grid the cache is for "
                        "(paper_architecture: the paper's shapes without its weight files)")
    p.add_argument("--grid-size", type=int, default=None, help="query grid side (default: the preset's)")
    p.add_argument("--track-horizon", type=int, default=None,
                   help="H_p, the model's track_horizon (default: the preset's)")
    p.add_argument("--delay-s", type=float, default=0.0)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    src = _make_source(a.source, a.size, a.fps, a.camera_key, replay=a.replay)
    tracker = make_tracker(a.tracker, checkpoint=a.checkpoint, repo_dir=a.repo_dir, device=a.device)
    preset = _cli_config(a.preset, a.track_horizon)
    spec = WindowSpec.from_config(preset)
    grid = a.grid_size or preset.track_grid[0]
    cache, key = a.cache, None
    if a.work_dir is not None:
        if a.size is None:
            p.error("--work-dir needs --size, the model's image_size (the recipes resize the frames to it)")
        tracker = tracker if tracker is not None else src.default_tracker()
        key = track_cache_key(src, tracker, spec, grid)
        cache = recipe_cache_dir(a.work_dir, *_source_name(a.source), src, tracker, spec, grid, key=key)
        print(f"track cache: {cache}", flush=True)
    stats = extract_tracks(src, cache, tracker, spec=spec, grid_size=grid, shard=a.shard,
                           progress=not a.no_progress, delay_s=a.delay_s, on_mismatch=a.on_mismatch, key=key)
    print(json.dumps(stats))
    return stats


if __name__ == "__main__":
    main()

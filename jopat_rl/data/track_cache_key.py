"""The key of a track cache: everything that determines its tracks, and the folder names derived from it.

:func:`track_cache_key` combines the source's content fingerprint (:func:`source_fingerprint`), the
tracker's own key (:func:`~jopat_rl.tracks.base.tracker_cache_key`), the query grid and the window
spec; :func:`recipe_cache_dir` names the folder the recipes read. :mod:`jopat_rl.data.track_cache`
stores the key beside the entries and rebuilds a cache whose key differs.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from jopat_rl.data.windows import WindowSpec
from jopat_rl.hashing import sha256_file
from jopat_rl.tracks.base import tracker_cache_key

__all__ = ["track_cache_key", "source_fingerprint", "recipe_source_name", "recipe_cache_dir", "key_digest",
           "KEY_VERSION"]

KEY_VERSION = 2  # bump when the entry layout or the meaning of a key field changes
_EDGE_BYTES = 1 << 20  # video files: hash the first and last MiB (plus the size), not gigabytes


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _lerobot_fingerprint(source) -> dict:
    """Root, cameras, size and content of a local LeRobot dataset: the metadata files' bytes
    (``meta/info.json``, tasks, ``meta/episodes/**``: episode lengths, timestamps, per-episode stats)
    and the size of every data and video file (a re-encoded video changes its size)."""
    root = Path(source.root).resolve()
    meta = {str(p.relative_to(root)): sha256_file(p) for p in sorted((root / "meta").rglob("*")) if p.is_file()}
    if "meta/info.json" not in meta:
        raise FileNotFoundError(f"{root}: no meta/info.json; the track cache cannot fingerprint this dataset")
    files = {str(p.relative_to(root)): p.stat().st_size for sub in ("data", "videos", "images")
             for p in sorted((root / sub).rglob("*")) if p.is_file()}
    cams = getattr(source, "camera_keys", None) or [source.camera_key]
    return {"kind": "lerobot", "repo_id": str(source.repo_id), "root": str(root), "cameras": list(cams),
            "size": _size(source), "meta": meta, "files": _sha256(json.dumps(files, sort_keys=True).encode())}


def _size(source):
    size = getattr(source, "size", None)
    return None if size is None else [int(x) for x in size]


def _frames_fingerprint(source) -> dict:
    """Any other source: the class, its size, and a hash of every episode's frames (a full pass;
    fine for the in-memory sources this fallback is for)."""
    h = hashlib.sha256()
    for e in source.episode_ids():
        px = source.load(e).data["pixels"]
        h.update(f"{e}:{tuple(px.shape)}:{px.dtype}".encode())
        h.update(px.contiguous().numpy().tobytes())
    return {"kind": f"{type(source).__module__}.{type(source).__qualname__}", "size": _size(source),
            "frames": h.hexdigest()}


def source_fingerprint(source) -> dict:
    """A JSON-able description of everything in ``source`` that the tracks depend on.

    ``source.cache_fingerprint()`` when the source defines it; a wrapper with a ``.source``
    (``MemoSource``) is looked through; then by kind: a LeRobot dataset (root, cameras, size,
    metadata and file sizes, see :func:`_lerobot_fingerprint`), a video folder (each file's name,
    size and edge hash), a Meta-World expert source (its task, episodes, steps, camera, size, seed and
    noise: the simulator is deterministic in these), and otherwise the frames themselves.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from jopat_rl.data.sources import EpisodeListSource
    >>> ep = lambda v: TensorDict({"pixels": torch.full((3, 3, 4, 4), v, dtype=torch.uint8)}, [3])
    >>> a, b = source_fingerprint(EpisodeListSource([ep(0)])), source_fingerprint(EpisodeListSource([ep(1)]))
    >>> a == b, a == source_fingerprint(EpisodeListSource([ep(0)]))
    (False, True)
    """
    if hasattr(source, "cache_fingerprint"):
        return source.cache_fingerprint()
    inner = getattr(source, "source", None)
    if inner is not None and hasattr(inner, "episode_ids"):
        return source_fingerprint(inner)
    if hasattr(source, "repo_id") and hasattr(source, "root"):
        return _lerobot_fingerprint(source)
    if hasattr(source, "files") and hasattr(source, "folder"):
        files = [[p.name, p.stat().st_size, sha256_file(p, _EDGE_BYTES)] for p in source.files]
        return {"kind": "video_folder", "folder": str(Path(source.folder).resolve()), "size": _size(source),
                "fps": getattr(source, "fps", None), "files": files}
    if type(source).__name__ == "MetaWorldExpertSource":
        return {"kind": "metaworld_expert", **{k: getattr(source, k) for k in ("task", "num_episodes", "steps",
                                                                               "camera", "seed", "noise")},
                "size": _size(source)}
    return _frames_fingerprint(source)


def track_cache_key(source, tracker, spec: WindowSpec, grid_size: int, margin: int | None = None) -> dict:
    """The key a track cache of ``source`` x ``tracker`` x grid x ``spec`` is stored under (JSON-able)."""
    return json.loads(json.dumps({
        "version": KEY_VERSION, "source": source_fingerprint(source), "tracker": tracker_cache_key(tracker),
        "grid_size": int(grid_size), "margin": margin, "window": dataclasses.asdict(spec)}))


def recipe_source_name(kind: str, ident: str) -> str:
    """The ``<name>`` of a recipe's track-cache folder: a LeRobot ``repo_id`` with ``/`` as ``_``, or a
    video folder's own name. The recipes and the track-cache command's ``--work-dir`` both use it.

    >>> recipe_source_name("lerobot", "lerobot/svla_so101_pickplace"), recipe_source_name("video_folder", "/d/clips")
    ('lerobot_svla_so101_pickplace', 'clips')
    """
    if kind == "lerobot":
        return str(ident).replace("/", "_")
    if kind in ("video_folder", "libero_hdf5"):  # the folder (or the first file) of the data
        return Path(ident).name
    raise ValueError(f"recipe track caches exist for lerobot, video_folder and libero_hdf5 sources, not kind={kind!r}")


def recipe_cache_dir(work_dir, kind: str, name: str, source, tracker, spec: WindowSpec, grid_size: int,
                     key: dict | None = None) -> Path:
    """The track-cache folder the recipes read for ``source``: ``work_dir/tracks/<kind>_<name>_<size>px_g<grid>_<digest
    of the content key>``. ``tracker=None`` is the source's default tracker. The track-cache command's
    ``--work-dir`` writes there too, so tracks extracted ahead of time (sharded) are the ones a recipe finds.
    ``key`` is ``track_cache_key(source, tracker, spec, grid_size)`` when the caller has computed it already
    (it fingerprints the source's content: worth doing once)."""
    tracker = tracker if tracker is not None else source.default_tracker()
    size = _size(source)
    key = key if key is not None else track_cache_key(source, tracker, spec, grid_size)
    px = f"{size[0]}px" if size else "native"
    return Path(work_dir) / "tracks" / f"{kind}_{name}_{px}_g{int(grid_size)}_{key_digest(key)}"


def key_digest(key: dict, n: int = 16) -> str:
    """Short SHA-256 of a key (folder names: caches for different keys can live side by side).

    >>> key_digest({"a": 1}) == key_digest({"a": 1}) != key_digest({"a": 2})
    True
    """
    return _sha256(json.dumps(key, sort_keys=True).encode())[:n]


def _key_diff(old, new, prefix="") -> list[str]:
    """Dotted paths of the fields where two keys differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new), key=str):
            out += _key_diff(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [prefix.rstrip(".")]

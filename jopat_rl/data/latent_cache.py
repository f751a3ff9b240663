"""On-disk cache of the frozen target encoder's latents: each future frame is encoded once per dataset.

The latent target of JOPAT (``future_latent``, the frozen E_o applied to ``o_{t+H:t+H+1}``) depends
only on the frames and the frozen encoder, never on the model being trained, so encoding it at
every training step (``JOPATLoss`` does that when a batch carries only ``future_pixels``) repeats
the same work each epoch; with the SDXL VAE it is most of a CPU step. This module encodes every
frame that some window uses as a future frame once, stores the latents as one memmap, and the
replay buffers then hand ``future_latent`` to the loss instead of ``future_pixels``.

Why our own code: torchrl's ``LazyMemmapStorage`` / tensordict's ``MemoryMappedTensor`` store
tensors, but neither keys a stored result by the function that made it, nor resumes a long
computation that was killed half-way; both are what a cache of an expensive frozen encoder needs.
The storage itself is tensordict's ``MemoryMappedTensor``; files are published like
:mod:`jopat_rl.atomic` does (temp file in the same folder, fsync, ``os.replace``).

Layout under ``root`` (one folder per key, so caches of two encoders coexist)::

    SDXLVAELatentEncoder-3f9a0c1b2d4e5f60/
        manifest.json          # the key's parts, shapes, shard size and finished shards (atomic)
        latents.memmap         # float32 [num_frames, C, h, w], once complete
        shard_00003.memmap     # a finished shard, while the build is incomplete
        .tmp-<pid>-<hex>-...   # being written (or left by a killed run; removed on rerun)

Key: sha256 of the encoder's identity and of the frames.

* The encoder's identity (:func:`encoder_identity`): its class, its configuration (the scalar
  settings of the module, e.g. ``downsample`` of the pooled-pixel stand-in or ``scaling_factor``,
  and a diffusers ``config`` such as the ``AutoencoderKL`` config), and a sha256 of the bytes of
  every parameter and buffer. Another VAE, other weights or another stand-in gives another key.
* The frames (:func:`frames_fingerprint`): a sha256 over the bytes, dtype and shape of the frames
  to encode, in order (or a caller-given ``fingerprint`` of the source, e.g. file names, sizes,
  mtimes and frame indices, to skip the hashing pass on a huge dataset).
* The compute dtype (fp32, or bf16 autocast; fp16 is refused: the SDXL VAE overflows in fp16).

A changed encoder or changed frames therefore lead to another folder and a fresh build; a stale
cache is never read. The device is not part of the key (CPU and GPU differ by rounding only).

Resume, kill -9 safe: the frames are split into shards of ``shard_size`` frames; each shard is
encoded in batches of ``batch_size``, written to a temp file, fsynced and published with
``os.replace``, then ``manifest.json`` is rewritten atomically with the shard listed. A restart
skips every shard that the manifest lists and whose file exists, and re-encodes the rest. When
every shard is done the shards are copied into ``latents.memmap`` (published the same way), the
manifest says ``complete`` and the shard files are deleted. One writer per cache is expected; a
second one wastes work but cannot corrupt it (same content, atomic renames).

Example:
    >>> import tempfile, torch
    >>> from jopat_rl.modules.latent_encoder import PooledPixelLatentEncoder
    >>> frames = torch.randint(0, 256, (10, 3, 32, 32), dtype=torch.uint8)
    >>> enc = PooledPixelLatentEncoder(8)
    >>> cache = build_latent_cache(frames, enc, tempfile.mkdtemp(), shard_size=4, progress=False)
    >>> cache.latents.shape, cache.stats["computed_shards"]
    (torch.Size([10, 4, 4, 4]), 3)
    >>> torch.allclose(cache.latents[:], enc(frames))
    True
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
import time
import uuid
from functools import partial
from pathlib import Path
from typing import Iterable

import torch
from tensordict import MemoryMappedTensor
from torch import nn

from jopat_rl import keys as K
from jopat_rl.atomic import atomic_write_text, sweep_stale_temps, temp_owner
from jopat_rl.hashing import module_sha256, to_jsonable

__all__ = ["LatentCache", "build_latent_cache", "encoder_identity", "frames_fingerprint", "cache_key",
           "attach_latent_cache", "latent_cache_enabled"]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


# --- the key ----------------------------------------------------------------------------------------
def _module_config(m: nn.Module) -> dict:
    """The settings that change what ``m`` computes beyond its tensors: public scalar attributes
    (``downsample``, ``scaling_factor``) and diffusers/transformers ``config`` objects of ``m`` and
    its children."""
    out = {k: v for k, v in vars(m).items()
           if not k.startswith("_") and k != "training" and isinstance(v, (int, float, str, bool, tuple))}
    for name, mod in [("", m), *m.named_modules()]:
        cfg = getattr(mod, "config", None)
        if cfg is not None and not isinstance(cfg, (int, float, str, bool)):
            d = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg)
            out[f"config:{name}"] = {k: v for k, v in d.items() if not str(k).startswith("_")}
    return to_jsonable(out)


def encoder_identity(encoder: nn.Module) -> dict:
    """``{"class", "config", "weights"}`` of a frozen encoder: what the cache key is made of.

    Example:
        >>> from jopat_rl.modules.latent_encoder import PooledPixelLatentEncoder
        >>> a, b = encoder_identity(PooledPixelLatentEncoder(8)), encoder_identity(PooledPixelLatentEncoder(4))
        >>> a["class"], a["config"], a == b
        ('jopat_rl.modules.latent_encoder.PooledPixelLatentEncoder', {'downsample': 8}, False)
    """
    cls = type(encoder)
    return {"class": f"{cls.__module__}.{cls.__qualname__}", "config": _module_config(encoder),
            "weights": module_sha256(encoder)}


def _frames_at(frames, index: torch.Tensor) -> torch.Tensor:
    x = frames[index]
    if not isinstance(x, torch.Tensor) or x.dtype != torch.uint8 or x.ndim != 4 or x.shape[1] != 3:
        got = f"{x.dtype} {list(x.shape)}" if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"frames: expected uint8 [n, 3, H, W] from frames[index], got {got}")
    return x


def frames_fingerprint(frames, index: torch.Tensor | None = None, chunk: int = 1024) -> str:
    """sha256 over the dtype, shape and bytes of ``frames[index]``, in order (``frames``: a uint8
    ``[N, 3, H, W]`` tensor or anything indexable by a long tensor, e.g. a
    :class:`~jopat_rl.data.buffers.FrameStore`)."""
    index = torch.arange(len(frames)) if index is None else torch.as_tensor(index, dtype=torch.long)
    h = hashlib.sha256(f"frames|{len(index)}|".encode())
    for a in range(0, len(index), chunk):
        x = _frames_at(frames, index[a:a + chunk]).contiguous()
        h.update(f"{x.dtype}|{list(x.shape[1:])}|".encode())
        h.update(x.numpy().tobytes())
    return h.hexdigest()


def cache_key(identity: dict, fingerprint: str, num_frames: int, dtype: torch.dtype = torch.float32) -> str:
    """sha256 of the encoder identity, the frames' fingerprint, their count and the compute dtype."""
    blob = json.dumps({"format": FORMAT_VERSION, "encoder": identity, "frames": fingerprint,
                       "num_frames": int(num_frames), "dtype": str(dtype).removeprefix("torch.")}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


# --- the cache folder -------------------------------------------------------------------------------
def _publish(tensor: torch.Tensor, path: Path) -> None:
    """Write ``tensor`` as a raw memmap file at ``path`` atomically (temp file, fsync, rename)."""
    tmp = path.parent / f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}-{path.name}"
    try:
        MemoryMappedTensor.from_tensor(tensor.contiguous(), filename=tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _manifest_shape(m: dict, where: Path) -> list[int]:  # [num_frames, C, h, w], checked
    shape = [m.get("num_frames"), *(m.get("latent_shape") or [None])]
    if len(shape) != 4 or not all(type(x) is int and x >= 1 for x in shape):
        raise ValueError(f"{where}: num_frames={m.get('num_frames')!r}, latent_shape={m.get('latent_shape')!r}; expected ints >= 1")
    return shape


def _open_rows(path: Path, shape) -> MemoryMappedTensor:
    """The float32 memmap ``path`` of ``shape`` if its size is exact (``from_filename`` grows a short file)."""
    need, found = 4 * int(torch.Size(shape).numel()), path.stat().st_size  # FileNotFoundError: see _consolidate
    if found != need:
        raise ValueError(f"{path}: expected {need} bytes (float32 {list(shape)}), found {found} bytes: "
                         f"truncated or not this cache's; delete the cache folder {path.parent} to rebuild it")
    return MemoryMappedTensor.from_filename(path, dtype=torch.float32, shape=torch.Size(shape))


class LatentCache:
    """One key's folder (module docstring); ``latents``: ``float32 [num_frames, C, h, w]``, row ``i`` of frame ``i``."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.stats: dict = {}

    @property
    def manifest_path(self) -> Path:
        return self.folder / "manifest.json"

    def manifest(self) -> dict | None:
        try:
            return json.loads(self.manifest_path.read_bytes())
        except FileNotFoundError:
            return None
        except ValueError as err:  # UnicodeDecodeError too: e.g. a planted pickle
            raise ValueError(f"{self.manifest_path} is not JSON ({err}); nothing was loaded") from None

    def write_manifest(self, m: dict) -> None:
        atomic_write_text(self.manifest_path, json.dumps(m, indent=1, sort_keys=True))

    def shard_path(self, i: int) -> Path:
        return self.folder / f"shard_{int(i):05d}.memmap"

    @property
    def latents_path(self) -> Path:
        return self.folder / "latents.memmap"

    @property
    def is_complete(self) -> bool:
        m = self.manifest()
        return bool(m and m.get("complete")) and self.latents_path.is_file()

    def done_shards(self) -> set[int]:
        """Shards the manifest lists as finished and whose file exists."""
        m = self.manifest() or {}
        return {int(i) for i in m.get("done", []) if self.shard_path(int(i)).is_file()}

    @property
    def latents(self) -> MemoryMappedTensor:
        if not self.is_complete:
            raise FileNotFoundError(f"{self.folder}: latent cache incomplete; run build_latent_cache to finish it")
        return _open_rows(self.latents_path, _manifest_shape(self.manifest(), self.manifest_path))

    def clean_stale(self) -> int:
        """Delete ``.tmp-*`` files left by dead writers; return how many."""
        return sweep_stale_temps(self.folder, owner=partial(temp_owner, field=1))  # names: .tmp-<pid>-<hex>-...


def _encode(encoder: nn.Module, x: torch.Tensor, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    if device.type == "cuda":
        x = x.pin_memory().to(device, non_blocking=True)
    with torch.no_grad(), torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32):
        z = encoder(x)
    return z.float().cpu()


def _resolve_device(device) -> torch.device:
    if device is None or device == "auto":
        return torch.device("cuda" if device == "auto" and torch.cuda.is_available() else "cpu")
    return torch.device(device)


def build_latent_cache(frames, encoder: nn.Module, root: str | os.PathLike, *, index: torch.Tensor | None = None,
                       shard_size: int = 1024, batch_size: int = 32, device=None, dtype: torch.dtype = torch.float32,
                       fingerprint: str | None = None, progress: bool = True, delay_s: float = 0.0) -> LatentCache:
    """Encode ``frames[index]`` with the frozen ``encoder`` into the cache under ``root``; resume-safe.

    Args:
        frames: uint8 ``[N, 3, H, W]`` tensor, or anything indexable by a long tensor that returns one
            (a :class:`~jopat_rl.data.buffers.FrameStore`).
        encoder: ``uint8 [n, 3, H, W] -> [n, C, h, w]``, e.g. ``make_latent_encoder(cfg)``.
        index: which frames, in which order (default: all); row ``i`` of the cache is ``frames[index[i]]``.
        shard_size: frames per resumable unit; batch_size: frames per encoder call.
        device: where to encode (``None``: CPU, ``"auto"``: CUDA when available); results stay on CPU.
            The encoder is moved there for the build and back afterwards.
        dtype: ``torch.float32`` or ``torch.bfloat16`` (autocast); part of the key.
        fingerprint: the frames' identity if the caller has one (skips hashing the frames).
        delay_s: sleep after each shard (throttling a shared machine).

    Returns the complete :class:`LatentCache`; its ``stats`` counts ``computed_shards`` and ``cached_shards``.
    """
    if dtype not in _DTYPES.values():
        raise ValueError(f"dtype: expected torch.float32 or torch.bfloat16 (never float16: the SDXL VAE "
                         f"overflows to NaN in fp16), got {dtype}")
    if shard_size < 1 or batch_size < 1:
        raise ValueError(f"shard_size and batch_size: expected >= 1, got {shard_size} and {batch_size}")
    index = torch.arange(len(frames)) if index is None else torch.as_tensor(index, dtype=torch.long).reshape(-1)
    n = len(index)
    if n == 0:
        raise ValueError("index: no frames to encode")
    device = _resolve_device(device)
    t0 = time.perf_counter()
    cache, m = _open_cache(frames, encoder, root, index, fingerprint, dtype, shard_size)
    stats = {"key": m["key"], "folder": str(cache.folder), "num_frames": n, "computed_shards": 0, "cached_shards": 0,
             "hash_seconds": round(time.perf_counter() - t0, 2)}
    if cache.is_complete:
        stats["cached_shards"] = -(-n // int(m["shard_size"]))
        cache.stats = stats
        return cache
    cache.clean_stale()
    shard_size = int(m["shard_size"])  # resume with the sharding the build started with
    shards = -(-n // shard_size)
    done = cache.done_shards()
    todo = [s for s in range(shards) if s not in done]
    stats["cached_shards"] = shards - len(todo)
    home = next(iter(encoder.parameters()), next(iter(encoder.buffers()), None))
    home = home.device if home is not None else torch.device("cpu")
    encoder.to(device)
    try:
        stats["computed_shards"] = _encode_shards(cache, frames, encoder, index, todo, shard_size, batch_size, device,
                                                  dtype, progress, delay_s)
    finally:
        encoder.to(home)
    _consolidate(cache, shards, shard_size)
    stats["seconds"] = round(time.perf_counter() - t0, 2)
    cache.stats = stats
    log.info("latent cache %s: %d shards computed, %d cached", cache.folder, stats["computed_shards"],
             stats["cached_shards"])
    return cache


def _open_cache(frames, encoder: nn.Module, root, index: torch.Tensor, fingerprint: str | None, dtype: torch.dtype,
                shard_size: int) -> tuple[LatentCache, dict]:
    """The cache folder of this build's key under ``root`` and its manifest (written when new)."""
    n = len(index)
    identity = encoder_identity(encoder)
    fp = fingerprint if fingerprint is not None else frames_fingerprint(frames, index)
    key = cache_key(identity, fp, n, dtype)
    cache = LatentCache(Path(root) / f"{type(encoder).__name__}-{key[:16]}")
    cache.folder.mkdir(parents=True, exist_ok=True)
    m = cache.manifest()
    if m is not None and (m.get("key"), m.get("num_frames")) != (key, n):  # a prefix collision, an edited manifest
        raise ValueError(f"{cache.manifest_path}: key {m.get('key')!r} with num_frames={m.get('num_frames')!r} "
                         f"does not match this build's {key!r} of {n} frames")
    if m is None:
        m = {"format": FORMAT_VERSION, "key": key, "encoder": identity, "frames_fingerprint": fp,
             "num_frames": n, "frame_shape": list(_frames_at(frames, index[:1]).shape[1:]),
             "dtype": str(dtype).removeprefix("torch."), "shard_size": int(shard_size), "done": [],
             "latent_shape": None, "complete": False}
        cache.write_manifest(m)
    return cache, m


def _encode_shards(cache: LatentCache, frames, encoder: nn.Module, index: torch.Tensor, todo: list[int],
                   shard_size: int, batch_size: int, device, dtype, progress: bool, delay_s: float) -> int:
    """Encode and publish the shards ``todo`` (each one resumable unit); returns how many."""
    from tqdm.auto import tqdm

    n, shards = len(index), -(-len(index) // shard_size)
    bar = tqdm(total=sum(min(shard_size, n - s * shard_size) for s in todo), unit="frame", file=sys.stderr,
               desc=f"latents {type(encoder).__name__} ({len(todo)}/{shards} shards)", disable=not progress)
    for s in todo:
        rows = index[s * shard_size:(s + 1) * shard_size]
        parts = []
        for a in range(0, len(rows), batch_size):
            parts.append(_encode(encoder, _frames_at(frames, rows[a:a + batch_size]), device, dtype))
            bar.update(len(parts[-1]))
        z = torch.cat(parts)
        if z.ndim != 4 or len(z) != len(rows):
            raise ValueError(f"encoder {type(encoder).__name__}: expected latents [n, C, h, w] with n={len(rows)} "
                             f"for uint8 [n, 3, H, W] frames, got {list(z.shape)}")
        _publish(z, cache.shard_path(s))
        m = cache.manifest()
        m["done"] = sorted(set(m["done"]) | {s})
        m["latent_shape"] = list(z.shape[1:])
        cache.write_manifest(m)
        if delay_s:
            time.sleep(delay_s)
    bar.close()
    return len(todo)


def _consolidate(cache: LatentCache, shards: int, shard_size: int) -> None:
    """Copy the finished shards into one ``latents.memmap``, publish it, mark complete, drop the shards."""
    if cache.is_complete:  # another writer (e.g. a second DDP rank) finished first and took the shards
        for s in range(shards):
            cache.shard_path(s).unlink(missing_ok=True)
        return
    m = cache.manifest()
    shape = _manifest_shape(m, cache.manifest_path)
    tmp = cache.folder / f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}-latents.memmap"
    try:
        out = MemoryMappedTensor.empty(shape, dtype=torch.float32, filename=tmp)
        for s in range(shards):
            a, b = s * shard_size, min((s + 1) * shard_size, shape[0])
            try:
                out[a:b] = _open_rows(cache.shard_path(s), [b - a, *shape[1:]])
            except FileNotFoundError:
                if cache.is_complete:  # another writer published latents.memmap meanwhile
                    return
                raise
        del out
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, cache.latents_path)
    finally:
        tmp.unlink(missing_ok=True)
    m["complete"] = True
    cache.write_manifest(m)
    for s in range(shards):
        cache.shard_path(s).unlink(missing_ok=True)


# --- the training data ------------------------------------------------------------------------------
def latent_cache_enabled(setting, model_cfg) -> bool:
    """``data.latent_cache``: ``true``, ``false`` or ``"auto"`` (default), which caches the latents
    of a real encoder (``latent_encoder != "pooled_pixels"``, where encoding dominates a step) and
    encodes the weight-free stand-in on the fly. ``false`` keeps ``future_pixels`` in the batches,
    for pixel augmentation before the encoder."""
    if setting is None or setting == "auto":
        return bool(model_cfg.has_latent) and model_cfg.latent_encoder != "pooled_pixels"
    if isinstance(setting, bool):
        return setting and bool(model_cfg.has_latent)
    raise ValueError(f"data.latent_cache: expected true, false or 'auto', got {setting!r}")


def _future_index(buffers: Iterable) -> torch.Tensor:
    key = K.FUTURE_PIXELS + "_index"
    parts = []
    for rb in buffers:
        n = len(rb)
        if n:
            parts.append(rb.storage[:n].get(key).reshape(-1))
    if not parts:
        raise ValueError(f"attach_latent_cache: no buffer holds {key!r} (frame-index windows)")
    return torch.cat(parts)


def attach_latent_cache(data, encoder, root: str | os.PathLike, *, enabled=True, device=None,
                        dtype: torch.dtype = torch.float32, batch_size: int = 32, shard_size: int = 1024,
                        fingerprint: str | None = None, progress: bool = True):
    """Encode the future frames of ``data``'s buffers once (:func:`build_latent_cache` under ``root``)
    and make the buffers return ``future_latent`` instead of ``future_pixels``. Returns ``data``.

    ``data`` has ``store`` (a :class:`~jopat_rl.data.buffers.FrameStore`) and replay buffers ``demo``
    and/or ``video`` built by :func:`~jopat_rl.data.buffers.window_buffer` (the recipes'
    ``TrainData``, :func:`~jopat_rl.data.builder.make_train_data`); data without a frame store (synthetic batches) is returned unchanged.
    ``encoder`` is the frozen target encoder, or a :class:`~jopat_rl.JOPATConfig` to build it
    from (``make_latent_encoder``); ``enabled`` is ``True``, ``False`` or ``"auto"``
    (:func:`latent_cache_enabled`, which then needs the config). ``fingerprint`` names the future
    frames (skips hashing them; it must change whenever they do). ``data.info["latent_cache"]``
    records the cache's stats.
    """
    from jopat_rl.config import JOPATConfig
    from jopat_rl.data.buffers import GatherFrames

    if isinstance(encoder, JOPATConfig):
        if not latent_cache_enabled(enabled, encoder):
            return data
        from jopat_rl.modules.latent_encoder import make_latent_encoder

        encoder = make_latent_encoder(encoder).eval()
    elif enabled is not True:
        if enabled is False:
            return data
        raise ValueError(f"enabled={enabled!r}: 'auto' needs the model's JOPATConfig as encoder")
    store = getattr(data, "store", None)
    buffers = [rb for rb in (getattr(data, "demo", None), getattr(data, "video", None)) if rb is not None]
    if store is None or not buffers:
        return data
    needed = torch.unique(_future_index(buffers))  # sorted: the cache is shared by every run on this data
    cache = build_latent_cache(store, encoder, root, index=needed, shard_size=shard_size, batch_size=batch_size,
                               device=device, dtype=dtype, fingerprint=fingerprint, progress=progress)
    rows = torch.full((store.size,), -1, dtype=torch.long)
    rows[needed] = torch.arange(len(needed))
    latents = cache.latents
    for rb in buffers:
        gathers = [t for t in getattr(rb, "_transform", []) if isinstance(t, GatherFrames)]
        if not gathers:
            raise ValueError("attach_latent_cache: a buffer has no GatherFrames transform (not a window_buffer)")
        for g in gathers:
            g.set_latents(latents, rows)
    info = getattr(data, "info", None)
    if isinstance(info, dict):
        info["latent_cache"] = cache.stats
    return data

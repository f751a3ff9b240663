"""Content hashes and JSON values for cache keys and weight manifests: one definition of "the same file",
"the same weights" and "a key field", shared by the track cache, the latent cache, the trackers' cache
keys, the CoTracker3 adapter and ``jopat_rl.pretrained_weights``.

Examples:
    >>> import torch
    >>> module_sha256(torch.nn.Linear(2, 2)) == module_sha256(torch.nn.Linear(2, 2))  # other random weights
    False
    >>> to_jsonable({"size": (8, 8), "fn": len}), is_jsonable((8, 8)), is_jsonable(len)
    ({'size': [8, 8], 'fn': '<built-in function len>'}, True, False)
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from torch import nn

__all__ = ["sha256_file", "module_sha256", "to_jsonable", "is_jsonable"]


def sha256_file(path: str | os.PathLike, edge: int | None = None, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file, or (``edge``, for large files) of its size and its first and last ``edge`` bytes."""
    h = hashlib.sha256()
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        if edge is None or size <= 2 * edge:
            while block := f.read(chunk):
                h.update(block)
        else:
            h.update(str(size).encode())
            h.update(f.read(edge))
            f.seek(size - edge)
            h.update(f.read(edge))
    return h.hexdigest()


def module_sha256(m: nn.Module) -> str:
    """SHA-256 over the name, dtype, shape and bytes of every parameter and buffer (persistent or not),
    in a fixed order."""
    h = hashlib.sha256()
    tensors = dict(m.named_parameters())
    tensors.update(dict(m.named_buffers()))
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{list(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def to_jsonable(v):
    """``v`` as a JSON value for a cache key: scalars as they are, tuples as lists, dict keys as strings,
    anything else as its ``repr``."""
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [to_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): to_jsonable(x) for k, x in v.items()}
    return repr(v)


def is_jsonable(v) -> bool:
    """Whether ``json.dumps`` takes ``v`` as it is (a key keeps such fields and leaves the others out)."""
    try:
        json.dumps(v)
    except (TypeError, ValueError):
        return False
    return True

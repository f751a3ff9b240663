"""Atomic file writes: a reader, or a run resumed after ``SIGKILL``, sees the old file or the new
one, never a partial one.

Every file jopat-rl writes goes through :func:`atomic_write`: the bytes go to a temp file in the
target's own folder (so the rename stays on one filesystem), are flushed and fsynced, then
published with one ``os.replace``; the folder is fsynced so the rename itself is durable. On any
error the temp file is removed and the target is left as it was.

Example:
    >>> import json, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "metrics.json"
    >>> _ = atomic_write_text(p, json.dumps({"success_rate": 0.5}))
    >>> json.loads(p.read_text())
    {'success_rate': 0.5}
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_write", "atomic_write_text", "atomic_torch_save", "pid_alive"]


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Yield an open temp file; when the block ends without error it replaces ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        try:  # make the rename itself durable
            dfd = os.open(path.parent, os.O_RDONLY)
            os.fsync(dfd)
            os.close(dfd)
        except OSError:
            pass
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "w") as f:
        f.write(text)
    return Path(path)


def atomic_torch_save(payload, path: str | os.PathLike) -> Path:
    """``torch.save(payload)`` to ``path`` atomically; returns the path."""
    import torch

    with atomic_write(path, "wb") as f:
        torch.save(payload, f)
    return Path(path)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists: lock files hold their owner's pid, and a lock whose owner is
    gone (killed) may be taken over."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

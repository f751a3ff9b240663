"""Atomic file writes: a reader, or a run resumed after ``SIGKILL``, sees the old file or the new
one, never a partial one.

Every file jopat-rl writes goes through :func:`atomic_write`: the bytes go to a temp file in the
target's own folder (so the rename stays on one filesystem), are flushed and fsynced, then
published with one ``os.replace``; the folder is fsynced so the rename itself is durable. On any
error the temp file is removed and the target is left as it was.

What a killed writer leaves behind (a ``.tmp-*`` entry of a cache, a checkpoint's ``.ckpt_*.tmp``) is
removed by :func:`sweep_stale_temps`, the one sweeper the track cache, the latent cache and the
checkpoint manager share.

A folder that must appear whole (a ``save_pretrained`` model directory) goes through
:func:`atomic_directory`: its files are written into a temp folder beside it, fsynced, and the
folder is renamed into place, so a killed writer leaves at most a hidden ``.<name>.<pid>.*.tmp`` folder,
never a half directory under the real name. A writer killed between moving the old folder aside and
moving the new one in leaves the old one under its backup name; :func:`recover_directory` (run by the
next save, and by a reader before it opens the folder) moves it back and sweeps dead writers' temps.

Example:
    >>> import json, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "metrics.json"
    >>> _ = atomic_write_text(p, json.dumps({"success_rate": 0.5}))
    >>> json.loads(p.read_text())
    {'success_rate': 0.5}
"""

from __future__ import annotations

import contextlib
import glob
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_write", "atomic_write_text", "atomic_torch_save", "atomic_directory", "pid_alive",
           "recover_directory", "sweep_stale_temps", "temp_owner"]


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
        _fsync_dir(path.parent)  # make the rename itself durable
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


def _fsync_dir(path: Path) -> None:
    try:
        dfd = os.open(path, os.O_RDONLY)
        os.fsync(dfd)
        os.close(dfd)
    except OSError:
        pass


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temp folder beside ``path``; when the block ends without error, every file in it
    is fsynced and the folder replaces ``path``.

    An existing ``path`` is first renamed aside (``.<name>.old.<pid>.*.tmp/<name>``) and removed after the
    new folder is in place (POSIX renames a folder only over an empty one), so a reader sees the old
    folder, the new one, or, for the instant between the two renames, none; never a partial one. A kill
    in that instant leaves the old folder under the backup name, which :func:`recover_directory` (run
    first here) moves back. On error the temp folder is removed and ``path`` is left as it was.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp()) / "model"
        >>> with atomic_directory(d) as tmp:
        ...     _ = (tmp / "config.json").write_text("{}")
        >>> sorted(p.name for p in d.iterdir())
        ['config.json']
    """
    import shutil

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"{path} exists and is not a folder; not replaced")
    path.parent.mkdir(parents=True, exist_ok=True)
    recover_directory(path)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp"))
    old = None
    try:
        yield tmp
        for f in tmp.rglob("*"):
            if f.is_file():
                with open(f, "rb+") as fh:
                    os.fsync(fh.fileno())
        _fsync_dir(tmp)
        if path.exists():
            old = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.old.{os.getpid()}.", suffix=".tmp"))
            os.replace(path, old / path.name)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _directory_temp_owner(temp: Path, name: str) -> int | None:
    """The writer's pid in an :func:`atomic_directory` temp name ``.<name>.[old.]<pid>.<random>.tmp``;
    ``None``: the name holds none."""
    rest = temp.name[len(name) + 2:]
    rest = rest[4:] if rest.startswith("old.") else rest
    try:
        return int(rest.split(".")[0])
    except ValueError:
        return None


def _dead(pid: int | None) -> bool:
    return pid != os.getpid() and (pid is None or not pid_alive(pid))


def recover_directory(path: str | os.PathLike) -> Path:
    """Repair what a killed :func:`atomic_directory` left beside ``path``; returns ``path``.

    When ``path`` is missing but a dead writer's backup ``.<name>.old.*.tmp/<name>`` holds the previous
    folder (the writer was killed between its two renames), that folder is moved back (the newest, if
    several). Then the dead writers' hidden ``.<name>.*.tmp`` folders are removed; a live writer's are kept.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp()) / "model"
        >>> (d.parent / ".model.old.999999999.x.tmp" / "model").mkdir(parents=True)  # a kill between renames
        >>> _ = recover_directory(d)
        >>> d.is_dir(), [p.name for p in d.parent.iterdir()]
        (True, ['model'])
    """
    import shutil

    path = Path(path)
    temps = [p for p in path.parent.glob(f".{glob.escape(path.name)}.*.tmp")
             if p.is_dir() and _dead(_directory_temp_owner(p, path.name))]
    if not path.exists():
        backups = [p / path.name for p in temps if p.name.startswith(f".{path.name}.old.") and (p / path.name).is_dir()]
        if backups:
            os.replace(max(backups, key=lambda b: b.stat().st_mtime), path)
            _fsync_dir(path.parent)
    for p in temps:
        shutil.rmtree(p, ignore_errors=True)
    return path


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


def temp_owner(path: Path, field: int = 2) -> int | None:
    """The writer's pid in a cache temp name, its ``field``-th ``-``-separated part (the track cache's
    ``.tmp-<what>-<pid>-<hex>``: 2; the latent cache's ``.tmp-<pid>-<hex>-<what>``: 1); ``None``: the name
    holds none.

    >>> temp_owner(Path(".tmp-episode_000003-4242-1a2b3c4d")), temp_owner(Path(".tmp-4242-1a2b-x"), 1)
    (4242, 4242)
    >>> temp_owner(Path(".tmp-x")) is None
    True
    """
    try:
        return int(path.name.split("-")[field])
    except (IndexError, ValueError):
        return None


def sweep_stale_temps(folder: str | os.PathLike, pattern: str = ".tmp-*", owner=temp_owner) -> int:
    """Delete the temp files and folders matching ``pattern`` in ``folder`` that no live writer owns; return
    how many. ``owner(path)`` gives a temp's writer pid: this process's own temps and those of a live
    process are kept, a dead writer's (or one whose name holds no pid, ``None``) are removed.

    >>> import tempfile
    >>> d = Path(tempfile.mkdtemp())
    >>> _ = (d / ".tmp-a-999999999-00").write_text(""), (d / f".tmp-b-{os.getpid()}-00").mkdir()
    >>> sweep_stale_temps(d), sorted(p.name.split("-")[1] for p in d.iterdir())
    (1, ['b'])
    """
    import shutil

    n = 0
    for p in Path(folder).glob(pattern):
        pid = owner(p)
        if pid == os.getpid() or (pid is not None and pid_alive(pid)):
            continue
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        n += 1
    return n

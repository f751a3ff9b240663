"""The per-episode results log of an evaluation: one JSON line per finished episode, appended atomically.

An evaluation at benchmark scale (LIBERO: 2,000 episodes) must lose nothing when it is killed. Each
finished episode is one line, written with a single ``write`` on an ``O_APPEND`` descriptor and
fsynced before the next episode is counted, so after ``kill -9`` the file holds every finished
episode, plus at most one truncated last line, which :meth:`EpisodeLog.read` ignores (and
:meth:`EpisodeLog.append` terminates before writing on). A record carries the evaluation's
``run`` identity (checkpoint and settings); a resumed run only reuses the records of its own identity,
so a different checkpoint never inherits them. (A rewrite-the-whole-file :func:`jopat_rl.atomic.atomic_write`
per episode would be atomic too, but quadratic in the number of episodes; an appended line is the
standard resumable log.)

Example:
    >>> import tempfile, pathlib
    >>> log = EpisodeLog(pathlib.Path(tempfile.mkdtemp()) / "episodes.jsonl", run="ckpt-a")
    >>> log.append({"key": "reach-v3|0|0", "success": True, "length": 40})
    >>> with open(log.path, "a") as f: _ = f.write('{"run": "ckpt-a", "key": "reach-v3|0|1", "succ')  # a kill
    >>> [r["key"] for r in log.read()]
    ['reach-v3|0|0']
    >>> log.append({"key": "reach-v3|0|1", "success": False, "length": 150})
    >>> sorted(log.finished())
    ['reach-v3|0|0', 'reach-v3|0|1']
    >>> EpisodeLog(log.path, run="ckpt-b").finished()
    {}
"""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["EpisodeLog"]


class EpisodeLog:
    """Append-only JSONL of episode records (dicts with a ``"key"``), tagged with ``run``."""

    def __init__(self, path: str | os.PathLike, run: str = "default"):
        self.path = Path(path)
        self.run = str(run)

    def append(self, record: dict) -> None:
        """Write ``record`` (plus ``"run"``) as one line: ``O_APPEND``, one ``write``, ``fsync``."""
        if "key" not in record:
            raise KeyError(f"key 'key': an episode record needs the episode's key, got {sorted(record)}")
        line = json.dumps({"run": self.run, **record}, sort_keys=True) + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            if _ends_without_newline(self.path):  # a line cut by a kill: end it, so it stays one bad line
                line = "\n" + line
            os.write(fd, line.encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def read(self, all_runs: bool = False) -> list[dict]:
        """The complete records of this ``run`` (all runs with ``all_runs``); lines that do not parse (the
        line a kill cut short) are skipped."""
        if not self.path.exists():
            return []
        out = []
        # bytes decoded leniently: a binary line (a planted pickle, a torn write) is one more line that does not parse
        for line in self.path.read_bytes().decode("utf-8", errors="replace").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and "key" in rec and (all_runs or rec.get("run") == self.run):
                out.append(rec)
        return out

    def finished(self) -> dict[str, dict]:
        """``key -> record`` of this run's finished episodes (the first record of a key wins)."""
        out: dict[str, dict] = {}
        for rec in self.read():
            out.setdefault(rec["key"], rec)
        return out


def _ends_without_newline(path: Path) -> bool:
    size = path.stat().st_size
    if size == 0:
        return False
    with open(path, "rb") as f:
        f.seek(size - 1)
        return f.read(1) != b"\n"

"""The per-step loss history of a training run, stored as columns of float64.

jopat-rl's own. A list of per-step dicts costs about 1 KB per step in CPython (a dict plus a
float object per value), so a long run grows its heap by ~1 GB per million steps just to keep
its loss curve (measured in ``benchmarks/bench_memory.py``). :class:`LossHistory` keeps one
``array('d')`` per key, 8 bytes per value, and still reads as a sequence of dicts, so callers
index, slice and iterate it as before. ``state()`` is what checkpoints store.

Example:
    >>> h = LossHistory()
    >>> h.append({"step": 1, "loss": 2.0}); h.append({"step": 2, "loss": 1.5, "lr": 1e-3})
    >>> len(h), h[-1], [r["loss"] for r in h[:1]]
    (2, {'step': 2, 'loss': 1.5, 'lr': 0.001}, [2.0])
    >>> LossHistory.from_state(h.state()).to_list() == h.to_list()
    True
"""
from __future__ import annotations

from array import array
from collections.abc import Iterable, Sequence

__all__ = ["LossHistory"]


class LossHistory(Sequence):
    """Rows of ``{key: float}`` (``step`` as ``int``); a key first seen at row ``i`` is absent before it."""

    def __init__(self, rows: Iterable[dict] = ()):
        self._cols: dict[str, array] = {}
        self._start: dict[str, int] = {}
        self._n = 0
        for r in rows:
            self.append(r)

    def append(self, row: dict) -> None:
        for k in row:
            if k not in self._cols:
                self._cols[k], self._start[k] = array("d"), self._n
        for k, col in self._cols.items():
            col.append(float(row.get(k, float("nan"))))
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def _row(self, i: int) -> dict:
        out = {}
        for k, col in self._cols.items():
            j = i - self._start[k]
            if j >= 0:
                out[k] = int(col[j]) if k == "step" else col[j]
        return out

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self._row(j) for j in range(*i.indices(self._n))]
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"LossHistory index {i} out of range ({self._n} rows)")
        return self._row(i)

    def to_list(self) -> list[dict]:
        return [self._row(i) for i in range(self._n)]

    def state(self) -> dict:
        """Columns as plain lists (what a checkpoint stores)."""
        return {"columns": {k: list(c) for k, c in self._cols.items()}, "start": dict(self._start), "rows": self._n}

    @classmethod
    def from_state(cls, state) -> LossHistory:
        """Inverse of :meth:`state`; also accepts the list of dicts that older checkpoints hold."""
        if isinstance(state, (list, tuple)):
            return cls(state)
        h = cls()
        h._cols = {k: array("d", v) for k, v in state["columns"].items()}
        h._start, h._n = dict(state["start"]), int(state["rows"])
        return h

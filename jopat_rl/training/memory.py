"""Resident memory of this process over a long run: sample it, reset the peak, judge the growth.

jopat-rl's own (no torchrl or psutil equivalent reads the *windowed* peak). On Linux the kernel
keeps the peak resident set (``VmHWM``) per process and lets the process reset it by writing
``5`` to ``/proc/self/clear_refs``. :class:`MemoryTrace` records ``VmRSS``, ``RssAnon`` (heap,
what a leak grows), ``RssFile`` (mapped files: memmapped replay buffers, shared libraries) and the
peak since the previous record, then resets the peak, so every row holds the peak of its own
window of steps. Elsewhere (no ``/proc``) only ``ru_maxrss`` is available and the peak is never reset.

Example:
    >>> trace = MemoryTrace()
    >>> row = trace.record(step=0)
    >>> sorted(row)
    ['anon_mb', 'file_mb', 'peak_mb', 'rss_mb', 'step']
    >>> block = bytearray(64 * 2**20)  # 64 MiB, touched
    >>> _ = trace.record(step=1)
    >>> trace.rows[-1]["anon_mb"] - trace.rows[0]["anon_mb"] > 60
    True
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools
import resource
import statistics
from dataclasses import dataclass, field

__all__ = ["read_memory", "reset_peak", "malloc_trim", "MemoryTrace"]

_FIELDS = {"VmRSS": "rss_mb", "VmHWM": "peak_mb", "RssAnon": "anon_mb", "RssFile": "file_mb"}


def read_memory() -> dict[str, float]:
    """``rss_mb``, ``peak_mb`` (since start or the last :func:`reset_peak`), ``anon_mb``, ``file_mb`` in MiB."""
    try:
        out = {}
        with open("/proc/self/status") as f:
            for line in f:
                name, _, value = line.partition(":")
                if name in _FIELDS:
                    out[_FIELDS[name]] = int(value.split()[0]) / 1024.0  # kB
        if len(out) == len(_FIELDS):
            return out
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux
    return {"rss_mb": peak, "peak_mb": peak, "anon_mb": float("nan"), "file_mb": float("nan")}


def reset_peak() -> bool:
    """Reset this process's peak RSS to its current RSS (Linux >= 4.0); ``False`` where impossible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


@functools.cache
def _libc_malloc_trim():
    try:
        return ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim
    except (OSError, AttributeError, TypeError):
        return None


def malloc_trim() -> bool:
    """Return freed heap pages to the kernel (glibc ``malloc_trim(0)``); ``False`` without glibc.

    A diagnostic: growth of ``RssAnon`` that ``malloc_trim`` takes back is memory the allocator
    keeps for reuse (fragmentation), not live objects.
    """
    fn = _libc_malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True


@dataclass
class MemoryTrace:
    """Rows of ``{step, rss_mb, peak_mb, anon_mb, file_mb}``; ``peak_mb`` is the peak since the previous row."""

    rows: list[dict] = field(default_factory=list)

    def __post_init__(self):
        reset_peak()

    def record(self, step: int) -> dict:
        row = {"step": int(step), **read_memory()}
        self.rows.append(row)
        reset_peak()
        return row

    def peak(self, start_step: int, end_step: int) -> float:
        """Largest windowed peak among rows with ``start_step < step <= end_step``."""
        sel = [r["peak_mb"] for r in self.rows if start_step < r["step"] <= end_step]
        if not sel:
            raise ValueError(f"MemoryTrace: no rows in steps ({start_step}, {end_step}]")
        return max(sel)

    def growth(self, warmup_steps: int, window_steps: int) -> dict:
        """Peak RSS of the first window after warm-up against the last window, and the heap slope.

        ``start_peak_mb``: peak over steps ``(warmup, warmup + window]``; ``end_peak_mb``: over the
        last ``window`` steps; ``anon_slope_mb_per_1k``: least-squares slope of ``anon_mb`` against
        step after warm-up (a leak shows here even while the peak is set by a transient).
        """
        last = self.rows[-1]["step"]
        start = self.peak(warmup_steps, warmup_steps + window_steps)
        end = self.peak(last - window_steps, last)
        pts = [(r["step"], r["anon_mb"]) for r in self.rows if r["step"] > warmup_steps]
        try:
            slope = 1000.0 * statistics.linear_regression(*zip(*pts)).slope
        except (statistics.StatisticsError, TypeError):  # fewer than 2 rows, or all at one step
            slope = float("nan")
        return {"start_peak_mb": start, "end_peak_mb": end, "peak_growth_mb": end - start,
                "anon_slope_mb_per_1k": slope, "steps": last}


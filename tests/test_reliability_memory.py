"""Long runs keep their memory flat (reliability catalogue, docs/reliability.md).

The full 20k-step measurement is ``benchmarks/bench_memory.py`` (a table, not a timed test).
Here a shorter run of the same loop (real Meta-World collection + ground-truth tracks + bounded
replay buffer + the real trainer with checkpoints) must not grow its heap, and the trace must
catch a leak of the size that would break a 20k-step run.
"""
import ctypes
import mmap
import sys

import pytest

from jopat_rl.training.memory import MemoryTrace, malloc_trim, read_memory, reset_peak

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")


def _touched(mib: int) -> mmap.mmap:
    """Fresh anonymous pages, all written: RSS grows by ``mib`` whatever the allocator holds."""
    m = mmap.mmap(-1, mib * 2**20, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)  # RssAnon, not shmem
    m.write(b"\x01" * (mib * 2**20))
    return m


@linux_only
def test_trace_windows_the_peak_and_sees_a_leak():
    assert reset_peak(), "the kernel refused to reset VmHWM (clear_refs)"
    trace = MemoryTrace()
    trace.record(0)
    _touched(64).close()  # a 64 MiB spike, unmapped before the next row
    trace.record(1)
    trace.record(2)
    assert trace.rows[1]["peak_mb"] - trace.rows[0]["rss_mb"] > 50  # the spike is in window 1 ...
    assert trace.rows[2]["peak_mb"] < trace.rows[1]["peak_mb"] - 50  # ... and not in window 2
    leak = []
    for step in range(3, 23):
        leak.append(_touched(1))  # 1 MiB per step
        trace.record(step)
    g = trace.growth(warmup_steps=2, window_steps=3)
    assert g["peak_growth_mb"] > 10 and g["anon_slope_mb_per_1k"] > 500, g


@linux_only
def test_malloc_trim_returns_freed_heap_that_glibc_kept():
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    blocks = [libc.malloc(4096) for _ in range(40_000)]  # ~160 MiB below the mmap threshold
    for b in blocks:
        ctypes.memset(b, 1, 4096)
    keep = blocks.pop()  # pins the top of the heap, so free() alone cannot shrink it
    for b in blocks:
        libc.free(b)
    held = read_memory()["anon_mb"]
    assert malloc_trim()
    released = held - read_memory()["anon_mb"]
    libc.free(keep)
    assert released > 100, f"malloc_trim gave back only {released:.1f} MiB of ~160 MiB freed"


# Run in a fresh interpreter: in the middle of the test suite the heap holds whatever earlier tests left
# (arenas, caches of other modules), and their late frees and lazy allocations showed up as a slope here.
_LONG_RUN = """
import json, sys, torch
from pathlib import Path
from benchmarks.bench_memory import long_run
torch.set_num_threads(1)
tmp = Path(sys.argv[1])
trace, counters = long_run(400, tmp, batch_size=4, collect_every=10, capacity=200, record_every=20,
                           ckpt_every=100, progress=False)
print(json.dumps({"growth": trace.growth(warmup_steps=150, window_steps=60), "counters": counters,
                  "rows": trace.rows, "checkpoints": len(list((tmp / "train" / "checkpoints").iterdir()))}))
"""


@linux_only
def test_collection_plus_training_run_keeps_its_heap_flat(tmp_path):
    import json
    import os
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    res = subprocess.run([sys.executable, "-c", _LONG_RUN, str(tmp_path)], cwd=root, env=env, capture_output=True,
                         text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-4000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    counters, g = out["counters"], out["growth"]
    # the 200-window buffer is full after ~10 episodes (100 steps); 30 more episodes overwrite it
    assert counters["windows_written"] > 3 * 200 and counters["buffer_windows"] == 200
    assert out["checkpoints"] >= 1
    # A 1 MiB-per-step leak gives ~250 MiB here; what remains is allocator noise and the
    # trainer's loss history (a few hundred bytes per step).
    assert g["peak_growth_mb"] < 25, (g, out["rows"])
    assert g["anon_slope_mb_per_1k"] < 40, (g, out["rows"])
    assert read_memory()["rss_mb"] > 0

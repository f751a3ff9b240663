"""Long-run memory: peak RSS of a tiny-preset collection + training run, at the start and at the end.

The run is a real online loop in one process:

* **collection**: every ``--collect-every`` training steps a new scripted-expert Meta-World
  episode is collected through ``MetaWorldEnv`` and a torchrl ``Collector``
  (:class:`~jopat_rl.data.sources.MetaWorldExpertSource`, 64x64, action noise), tracked with
  the simulator's ground truth
  (:func:`~jopat_rl.data.windows.compute_window_tracks`) and cut into window samples that go
  into a torchrl ``TensorDictReplayBuffer`` over ``LazyMemmapStorage`` (``--capacity`` windows,
  round-robin overwrite, so the buffer is bounded as in any long run);
* **training**: :func:`jopat_rl.training.train` (``JOPATLoss``, AdamW, EMA, LR schedule, loss
  history, checkpoints every ``--ckpt-every`` steps) samples its batches from that buffer.

A :class:`~jopat_rl.training.memory.MemoryTrace` records RSS every ``--record-every`` steps and
resets the kernel's peak counter, so every row holds the peak of its window. The table compares
the peak of the first window after warm-up (the buffer has filled by then) with the last window,
and fits the slope of the heap (``RssAnon``) after warm-up. ``RssFile`` is the memmapped buffer
and the shared libraries: file-backed pages the kernel can drop, listed apart.

Usage::

    PYTHONPATH=. python benchmarks/bench_memory.py                 # 20k steps (about 40 min on 2 idle cores)
    PYTHONPATH=. python benchmarks/bench_memory.py --steps 2000 --warmup-steps 500
    PYTHONPATH=. python benchmarks/bench_memory.py --trim-every 100   # allocator retention vs live memory
"""

from __future__ import annotations

import argparse
import datetime
import sys
import tempfile
import time
from pathlib import Path

import torch
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from jopat_rl import JOPATConfig
from jopat_rl.data.sources import MetaWorldExpertSource
from jopat_rl.data.windows import WindowSpec, build_window_samples, compute_window_tracks
from jopat_rl.tracks.grid import query_grid
from jopat_rl.training import TrainConfig, train
from jopat_rl.training.memory import MemoryTrace, malloc_trim
from recipes.common.builders import make_model


def long_run(steps: int, run_dir: str | Path, *, batch_size: int = 4, collect_every: int = 20, episode_steps: int = 40,
             capacity: int = 2000, record_every: int = 100, ckpt_every: int = 2000, task: str = "reach-v3",
             seed: int = 0, progress: bool = True, on_step=None,
             trim_every: int = 0) -> tuple[MemoryTrace, dict]:
    """Run the loop above for ``steps`` training steps; return the trace and counters.

    ``on_step(step, batch)`` is called after every sampled batch (tests use it to inject a leak
    and check that the trace sees it). ``trim_every > 0`` calls :func:`malloc_trim` every that
    many steps, to tell allocator retention from live memory.
    """
    run_dir = Path(run_dir)
    cfg = JOPATConfig.tiny()
    spec = WindowSpec.from_config(cfg)
    source = MetaWorldExpertSource(task, num_episodes=10**9, steps=episode_steps, camera="corner",
                                   size=(cfg.image_size, cfg.image_size), seed=seed, noise=0.1)
    queries = query_grid(cfg.image_size, cfg.image_size, cfg.track_grid[0])
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(capacity, scratch_dir=run_dir / "buffer"),
                                batch_size=batch_size)
    model = make_model(cfg, demo_actions=torch.tensor([[-1.0] * 4, [1.0] * 4]), seed=seed)
    trace = MemoryTrace()
    counters = {"episodes": 0, "env_steps": 0, "windows_written": 0, "step": 0}

    def collect():
        ep = source.load(counters["episodes"])
        tracks = compute_window_tracks(ep.track_frames, source.default_tracker(), queries, spec,
                                       episode=ep.episode_id)
        rb.extend(build_window_samples(ep.data, tracks, spec, action_dim=ep.data["action"].shape[-1], frames="pixels",
                                       episode_id=ep.episode_id))
        counters["episodes"] += 1
        counters["env_steps"] += episode_steps
        counters["windows_written"] += int(tracks.batch_size[0])

    while len(rb) < batch_size:
        collect()
    trace.record(0)

    def sample_batch():
        step = counters["step"]
        if step and step % collect_every == 0:
            collect()
        batch = rb.sample()
        if on_step is not None:
            on_step(step, batch)
        counters["step"] = step + 1
        if trim_every and counters["step"] % trim_every == 0:
            malloc_trim()
        if counters["step"] % record_every == 0:
            trace.record(counters["step"])
        return batch

    tc = TrainConfig(steps=steps, lr=3e-4, warmup_steps=50, ckpt_every=ckpt_every, log_every=50, seed=seed,
                     resume=False)
    t0 = time.perf_counter()
    try:
        train(model, sample_batch, tc, run_dir / "train", name="long_run", progress=progress)
    finally:
        source.close()
    counters["seconds"] = round(time.perf_counter() - t0, 1)
    counters["buffer_windows"] = len(rb)
    return trace, counters


def table(trace: MemoryTrace, growth: dict, points: int = 6) -> str:
    rows = trace.rows
    picks = sorted({rows[round(i * (len(rows) - 1) / (points - 1))]["step"] for i in range(points)})
    lines = ["| step | RSS MiB | peak RSS since previous row MiB | heap (RssAnon) MiB | file-backed (RssFile) MiB |",
             "|---|---|---|---|---|"]
    for r in rows:
        if r["step"] in picks:
            lines.append(f"| {r['step']} | {r['rss_mb']:.1f} | {r['peak_mb']:.1f} | {r['anon_mb']:.1f} | "
                         f"{r['file_mb']:.1f} |")
    g = growth
    lines += ["", "| measure | value |", "|---|---|",
              f"| peak RSS, first window after warm-up (MiB) | {g['start_peak_mb']:.1f} |",
              f"| peak RSS, last window (MiB) | {g['end_peak_mb']:.1f} |",
              f"| peak growth (MiB) | {g['peak_growth_mb']:+.1f} |",
              f"| heap slope after warm-up (MiB per 1k steps) | {g['anon_slope_mb_per_1k']:+.3f} |"]
    return "\n".join(lines)


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000, help="training steps")
    p.add_argument("--warmup-steps", type=int, default=2000, help="steps before the 'start' window")
    p.add_argument("--window-steps", type=int, default=1000, help="length of the start and end windows")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--collect-every", type=int, default=20, help="one new episode per this many training steps")
    p.add_argument("--capacity", type=int, default=2000, help="replay buffer capacity (windows)")
    p.add_argument("--record-every", type=int, default=100)
    p.add_argument("--trim-every", type=int, default=0,
                   help="call glibc malloc_trim(0) every this many steps (0: never); a diagnostic")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--run-dir", default=None, help="default: a temporary folder")
    p.add_argument("--out", default=None, help="also write the markdown table here")
    args = p.parse_args(argv)
    if args.warmup_steps + args.window_steps > args.steps - args.window_steps:
        p.error(f"--steps {args.steps} must exceed --warmup-steps + 2 x --window-steps")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_sampling import load_average, machine_info

    torch.set_num_threads(args.threads)
    cmd = "python benchmarks/bench_memory.py " + " ".join(sys.argv[1:] if argv is None else argv)
    header = [f"command: `{cmd}`", f"machine: {machine_info('cpu')}",
              f"date: {datetime.datetime.now().isoformat(timespec='seconds')}; load average at start: {load_average()}"]
    print("\n".join(header), file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_memory-") as tmp:
        trace, counters = long_run(args.steps, args.run_dir or tmp, batch_size=args.batch_size,
                                   collect_every=args.collect_every, capacity=args.capacity,
                                   record_every=args.record_every, trim_every=args.trim_every)
    growth = trace.growth(args.warmup_steps, args.window_steps)
    header.append(f"load average at end: {load_average()}")
    header.append(f"run: {counters['step']} training steps (batch {args.batch_size}), {counters['episodes']} episodes = "
                  f"{counters['env_steps']} env steps, {counters['windows_written']} windows written into a "
                  f"{args.capacity}-window buffer, {counters['seconds']} s")
    out = "\n".join(header) + "\n\n" + table(trace, growth) + "\n"
    print(out)
    if args.out:
        Path(args.out).write_text(out)
    return out


if __name__ == "__main__":
    main()

"""Tracker and buffer throughput, and LK-vs-GT TAP-Vid scores on Meta-World.

    MUJOCO_GL=egl python benchmarks/bench_tracks.py                 # tracks/s per tracker, batches/s
    MUJOCO_GL=egl python benchmarks/bench_tracks.py --tapvid        # LK vs simulator GT (TAP-Vid metrics)
    python benchmarks/bench_tracks.py --windows                      # a whole episode's windows: LK vs the
                                                                     # CoTracker3 adapter, per anchor vs batched
    python benchmarks/bench_tracks.py --windows --cotracker-checkpoint scaled_offline.pth \
        --cotracker-repo-dir co-tracker --device cuda               # the real CoTracker3 (not run here)

``--windows`` times the track cache's unit of work, all anchor windows of one episode, in one run:
Lucas-Kanade (one call per window) and the CoTracker3 adapter called once per window and batched
(``track_windows``: all queries of ``anchors_per_call`` windows per model call). Without a checkpoint
the adapter wraps a stand-in module with the hub model's interface that does no tracking, so its
rows time **only the adapter** (video conversion, query layout, gathering), not CoTracker3.

A "track" is one query point followed over a 19-frame window (reference + 18... see --frames);
tracks/s = 625 * windows / s at 224x224.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch


def bench_trackers(size=224, frames=19, reps=5):
    from jopat_rl.data.sources import MetaWorldExpertSource
    from jopat_rl.tracks.grid import query_grid
    from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

    src = MetaWorldExpertSource("reach-v3", num_episodes=1, steps=frames, size=(size, size))
    t0 = time.perf_counter()
    ep = src.load(0)
    t_roll = (time.perf_counter() - t0) / frames
    q = query_grid(size, size)
    rows = []
    lk = LucasKanadeTracker()
    lk.track(ep.data["pixels"], q)
    t0 = time.perf_counter()
    for _ in range(reps):
        lk.track(ep.data["pixels"], q)
    dt = (time.perf_counter() - t0) / reps
    rows.append(("lucas_kanade", dt, len(q) / dt))
    gt = src.default_tracker()
    t0 = time.perf_counter()
    for _ in range(reps):
        gt.track(ep.track_frames, q)
    dt = (time.perf_counter() - t0) / reps
    rows.append(("sim_gt (projection, frames observed)", dt, len(q) / dt))
    d = src.env.mj_data
    t0 = time.perf_counter()
    for _ in range(frames):
        gt.observe(d)
    t_obs = (time.perf_counter() - t0)
    rows.append(("sim_gt (incl. depth+seg render of 19 frames)", dt + t_obs, len(q) / (dt + t_obs)))
    print(f"# {len(q)} points, {frames} frames, {size}x{size}; Meta-World collection (env + Collector, RGB, "
          f"depth+seg replay) {1000 * t_roll:.1f} ms/step")
    print(f"{'tracker':48s} {'s/window':>10s} {'tracks/s':>12s}")
    for name, dt, tps in rows:
        print(f"{name:48s} {dt:10.4f} {tps:12.0f}")
    print(f"{'cotracker3':48s} {'n/a':>10s} {'n/a':>12s}  (no checkpoint here; --windows times the adapter)")
    return ep


class _StandIn(torch.nn.Module):
    """The hub model's interface, no tracking: every point stays at its query (adapter cost only)."""

    def forward(self, video, queries):
        B, T = video.shape[:2]
        return (queries[:, None, :, 1:].expand(B, T, -1, 2).clone(),
                torch.ones(B, T, queries.shape[1], dtype=torch.bool, device=video.device))


def bench_windows(size=224, T=60, horizon=19, grid=25, checkpoint=None, repo_dir=None, device="cpu",
                  anchors_per_call=16, seed=0, reps=5):
    """tracks/s over all anchor windows of one synthetic ``T``-frame episode (a moving texture)."""
    import cv2
    import numpy as np

    from jopat_rl import JOPATConfig
    from jopat_rl.data.windows import WindowSpec, anchor_steps, compute_window_tracks
    from jopat_rl.tracks.cotracker import CoTrackerTracker
    from jopat_rl.tracks.grid import query_grid
    from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

    rng = np.random.default_rng(seed)
    canvas = cv2.GaussianBlur(rng.uniform(0, 255, (3 * size, 3 * size, 3)).astype(np.float32), (0, 0), 2.0)
    canvas = cv2.normalize(canvas, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    frames = torch.from_numpy(np.stack([canvas[t:t + size, t // 2:t // 2 + size] for t in range(T)]))
    frames = frames.permute(0, 3, 1, 2).contiguous()  # uint8 [T, 3, H, W], as the sources give them
    spec = WindowSpec.from_config(JOPATConfig.paper_architecture().replace(track_horizon=horizon,
                                                                           track_time_padding=-horizon % 4))
    anchors = anchor_steps(T, spec)
    q = query_grid(size, size, grid)
    model = dict(checkpoint=checkpoint, repo_dir=repo_dir) if checkpoint else dict(model=_StandIn())
    what = "CoTracker3" if checkpoint else "adapter only, stand-in model"

    class PerAnchor:  # hide track_windows: the track cache's one-call-per-window path
        def __init__(self, t):
            self.t, self.name = t, t.name

        def __call__(self, f, qq):
            return self.t.track(f, qq)

    runs = [("lucas_kanade (one call per window)", LucasKanadeTracker())]
    ct = CoTrackerTracker(**model, device=device, anchors_per_call=anchors_per_call)
    runs.append((f"cotracker3 [{what}] one call per window", PerAnchor(ct)))
    ct_b = CoTrackerTracker(**model, device=device, anchors_per_call=anchors_per_call)
    runs.append((f"cotracker3 [{what}] batched, {anchors_per_call} windows/call", ct_b))
    n = len(anchors)
    print(f"# one episode: {T} frames {size}x{size}, {n} anchor windows of {horizon + 1} frames x {len(q)} points "
          f"= {n * len(q)} tracks; device {device}; torch threads {torch.get_num_threads()}")
    print(f"{'tracker':58s} {'s/episode':>10s} {'tracks/s':>10s} {'calls':>6s} {'vs LK':>7s}")
    base = None
    for name, trk in runs:
        compute_window_tracks(frames[: horizon + 2], trk, q, spec, anchors[:1], batched=True)  # warm-up
        times = []
        for _ in range(1 if base is None else reps):  # LK once (slow); the adapter rows: best of `reps`
            calls0 = getattr(getattr(trk, "t", trk), "calls", None)
            t0 = time.perf_counter()
            compute_window_tracks(frames, trk, q, spec, anchors, batched=True)
            if device != "cpu" and torch.cuda.is_available():
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        dt = min(times)
        calls = getattr(getattr(trk, "t", trk), "calls", None)
        base = base or dt
        print(f"{name:58s} {dt:10.3f} {n * len(q) / dt:10.0f} {'' if calls is None else calls - calls0:>6} "
              f"{base / dt:7.2f}x")


def bench_buffer(size=224, batch=32, iters=50, ratio=0.5):
    from tensordict import TensorDict

    from jopat_rl import JOPATConfig
    from jopat_rl.data.buffers import FrameStore, mixed_buffer, window_buffer
    from jopat_rl.data.windows import WindowSpec, build_window_samples

    spec = WindowSpec.from_config(JOPATConfig.paper_architecture())  # 224 px, 25 x 25 = 625 queries, H_p = 19
    tmp = tempfile.mkdtemp()
    store = FrameStore(400, f"{tmp}/frames")
    T, N = 100, 625
    samples = []
    for e, af in ((0, False), (1, True)):
        px = torch.randint(0, 255, (T, 3, size, size), dtype=torch.uint8)
        off = store.add(px)
        n = T - 1
        tr = TensorDict({"tracks": torch.rand(n, 19, N, 2) * size, "visibility": torch.ones(n, 19, N, dtype=torch.bool),
                         "track_mask": torch.arange(19)[None] < (T - 1 - torch.arange(n))[:, None],
                         "step": torch.arange(n)}, [n])
        ep = TensorDict({"pixels": px} if af else {"pixels": px, "action": torch.randn(T, 4)}, [T])
        samples.append(build_window_samples(ep, tr, spec, action_dim=4, frames="index", frame_offset=off, episode_id=e))
    mb = mixed_buffer(window_buffer(samples[0], store, f"{tmp}/d"), window_buffer(samples[1], store, f"{tmp}/v"),
                      ratio, batch)
    mb.sample()
    t0 = time.perf_counter()
    for _ in range(iters):
        mb.sample()
    dt = (time.perf_counter() - t0) / iters
    print(f"mixed buffer: batch {batch}, {size}x{size}, N={N}: {1 / dt:.1f} batches/s ({batch / dt:.0f} samples/s)")


def tapvid(tasks=("reach-v3", "push-v3", "pick-place-v3"), episodes=2, steps=60, size=224, stride=10, camera="corner"):
    from jopat_rl.data.sources import MetaWorldExpertSource
    from jopat_rl.tracks.grid import query_grid
    from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker
    from jopat_rl.tracks.metrics import tapvid_metrics

    lk = LucasKanadeTracker()
    q = query_grid(size, size)
    P, PV, G, GV = [], [], [], []
    for task in tasks:
        src = MetaWorldExpertSource(task, num_episodes=episodes, steps=steps, camera=camera, size=(size, size))
        gt = src.default_tracker()
        for e in range(episodes):
            ep = src.load(e)
            for t in range(0, steps - 19, stride):
                g = gt.track(ep.track_frames[t:t + 20], q)
                p = lk.track(ep.data["pixels"][t:t + 20], q)
                P.append(p.tracks[1:]), PV.append(p.visibility[1:]), G.append(g.tracks[1:]), GV.append(g.visibility[1:])
        src.close()
    m = tapvid_metrics(torch.stack(P), torch.stack(PV), torch.stack(G), torch.stack(GV))
    print(f"# LK vs simulator GT: tasks={','.join(tasks)} episodes={episodes} steps={steps} camera={camera} "
          f"{size}x{size}, {len(P)} windows of 19 steps x 625 points (native px)")
    for k, v in m.items():
        print(f"{k:28s} {v:.3f}")
    return m


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--tapvid", action="store_true")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--windows", action="store_true")
    ap.add_argument("--frames", type=int, default=60, help="--windows: episode length")
    ap.add_argument("--cotracker-checkpoint", default=None)
    ap.add_argument("--cotracker-repo-dir", default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--anchors-per-call", type=int, default=16)
    a = ap.parse_args()
    if a.windows:
        bench_windows(a.size, a.frames, checkpoint=a.cotracker_checkpoint, repo_dir=a.cotracker_repo_dir,
                      device=a.device, anchors_per_call=a.anchors_per_call)
    elif a.tapvid:
        tapvid(size=a.size)
    else:
        bench_trackers(a.size)
        bench_buffer(a.size)

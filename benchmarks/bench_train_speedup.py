"""Training steps/s of two source trees (e.g. a8a419c and this one), alternated in one invocation.

Each *arm* is a source tree plus ``TrainConfig`` options. One run of an arm is a fresh
subprocess with ``PYTHONPATH=<tree>`` that trains ``JOPATConfig.tiny()`` with that tree's own
:func:`jopat_rl.training.train` on one fixed synthetic batch
(:func:`jopat_rl.data.synthetic.make_synthetic_batch`, seed 0; by default every second sample is
action-free, as in a mixed demo/video batch). A step is timed as the interval between two
consecutive ``sample_batch()`` calls, so it is the whole ``train()`` step: sampling, forward and
loss, the finiteness check, backward, grad clipping, AdamW, LR schedule, EMA and the history row.
The first ``--warmup`` steps (with ``compile`` they include the compilation) are left out and
reported as "warm-up s", from the call of ``train()`` to the first timed step. Repetitions run
the arms in ABBA order, so slow drift of the machine's load hits every arm alike; the ratio of
an arm is taken per repetition against the first arm of the same repetition (paired), and its
median and range are printed.

``--equivalence N`` also runs every arm once for ``N`` steps at the same seed and compares its
per-step losses with the first arm's (bitwise count, max relative difference), and
``--final-steps K`` runs a K-step training per arm plus the first arm at another seed (the
seed-to-seed noise) and compares the mean loss of the last 20% of steps.

Usage::

    PYTHONPATH=. python benchmarks/bench_train_speedup.py \\
        --arm old=/work/wt-a8a --arm new=. --arm 'new-bf16=.:{"precision": "bf16"}' \\
        --reps 4 --warmup 5 --steps 30 --threads 1 --equivalence 30 --final-steps 300
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import time

# ----------------------------------------------------------------------------------- worker
# Phases of a train() step, timed by wrapping what train() calls (the same in both trees):
# (owner path, attribute, label). "other" is the rest of the step: LR schedule, finiteness
# check and history row (the host syncs), tqdm and timeit.
PHASES = (
    ("jopat_rl.training.distributed:LossWrapper", "forward", "forward + loss"),
    ("jopat_rl.modules.world_model:JOPATWorldModel", "encode_observation", "  observation encoder (CNN)"),
    ("jopat_rl.modules.world_model:JOPATWorldModel", "encode_future", "  target latents (frozen)"),
    ("jopat_rl.modules.world_model:JOPATWorldModel", "denoise", "  denoise (tokenisers, DiT, heads)"),
    ("torch:Tensor", "backward", "backward"),
    ("torch.nn.utils", "clip_grad_norm_", "grad clip"),
    ("torch.optim:AdamW", "step", "AdamW step"),
    ("jopat_rl.training.ema:EMA", "update", "EMA update"),
)
TOP_LEVEL = ("forward + loss", "backward", "grad clip", "AdamW step", "EMA update")


def install_phase_timers(acc: dict) -> None:
    """Wrap each of :data:`PHASES` so that its wall time adds up in ``acc[label]``."""
    import functools
    import importlib

    for path, attr, label in PHASES:
        module, _, cls = path.partition(":")
        owner = importlib.import_module(module)
        owner = getattr(owner, cls) if cls else owner
        fn = getattr(owner, attr)

        def timed(*a, _fn=fn, _label=label, **k):
            t = time.perf_counter()
            try:
                return _fn(*a, **k)
            finally:
                acc[_label] = acc.get(_label, 0.0) + time.perf_counter() - t

        setattr(owner, attr, functools.wraps(fn)(timed))


def run_worker(spec: dict) -> dict:
    """Train in this process (the tree on PYTHONPATH) and return step times and losses."""
    import tempfile

    import torch

    torch.set_num_threads(spec["threads"])
    from jopat_rl import JOPATConfig
    from jopat_rl.data.synthetic import make_synthetic_batch
    from jopat_rl.modules import JOPATWorldModel
    from jopat_rl.training import TrainConfig, train

    cfg = JOPATConfig.tiny()
    b = spec["batch"]
    action_free = (torch.arange(b) % 2 == 1) if spec["action_free"] else None
    batch = make_synthetic_batch(cfg, batch=b, seed=0, action_free=action_free)
    torch.manual_seed(spec["seed"])
    model = JOPATWorldModel(cfg)
    stamps: list[tuple[float, float]] = []
    acc: dict[str, float] = {}
    phases: list[dict[str, float]] = []  # per step
    if spec.get("profile"):
        install_phase_timers(acc)

    def sample_batch():
        stamps.append((time.perf_counter(), time.process_time()))
        if len(stamps) > 1:
            phases.append(dict(acc))
            acc.clear()
        return batch

    steps = spec["steps"]
    tc = TrainConfig(steps=steps, seed=spec["seed"], log_every=10**9, ckpt_every=0, **spec["train"])
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        res = train(model, sample_batch, tc, tmp, progress=False)
    wall = [b[0] - a[0] for a, b in zip(stamps, stamps[1:])]
    cpu = [b[1] - a[1] for a, b in zip(stamps, stamps[1:])]
    return {
        "jopat_rl": __import__("jopat_rl").__file__,
        "step_wall": wall,
        "step_cpu": cpu,
        # train() called -> first timed step begins: setup, warm-up steps and any compilation
        "warmup_s": stamps[spec["warmup"]][0] - t0,
        "losses": [row["loss"] for row in res.history],
        "phases": phases,
    }


def profile_data(batch: int, seed: int = 0, repeats: int = 50) -> dict:
    """ms per batch of the Meta-World data path (this tree): ``mixed_buffer`` (50% demos) over two
    ``window_buffer``s on ``LazyMemmapStorage``, frames gathered from a ``FrameStore`` by
    ``GatherFrames`` and tracks read from a ``TrackCache``, as the recipes build it."""
    import tempfile

    import torch
    from tensordict import TensorDict

    from jopat_rl import JOPATConfig
    from jopat_rl import keys as K
    from jopat_rl.data.buffers import FrameStore, GatherFrames, mixed_buffer, samples_from_source, window_buffer
    from jopat_rl.data.sources import EpisodeListSource
    from jopat_rl.data.track_cache import TrackCache, extract_tracks
    from jopat_rl.data.windows import WindowSpec

    cfg = JOPATConfig.tiny()
    spec = WindowSpec.from_config(cfg)
    g = torch.Generator().manual_seed(seed)

    def episodes(n):
        return [TensorDict({K.PIXELS: torch.randint(0, 256, (40, 3, cfg.image_size, cfg.image_size), dtype=torch.uint8,
                                                    generator=g),
                            K.ACTION: torch.rand(40, cfg.action_dim, generator=g) * 2 - 1}, [40]) for _ in range(n)]

    gather = {"s": 0.0}
    forward = GatherFrames.forward

    def timed_forward(self, td):
        t = time.perf_counter()
        try:
            return forward(self, td)
        finally:
            gather["s"] += time.perf_counter() - t

    with tempfile.TemporaryDirectory() as tmp:
        store = FrameStore(1000, f"{tmp}/frames")
        buffers = []
        for i, action_free in enumerate((False, True)):
            source = EpisodeListSource(episodes(4))
            extract_tracks(source, f"{tmp}/tracks{i}", spec=spec, grid_size=cfg.track_grid[0], progress=False)
            samples = samples_from_source(source, TrackCache(f"{tmp}/tracks{i}"), store, spec,
                                          action_dim=cfg.action_dim, action_free=action_free)
            buffers.append(window_buffer(samples, store, f"{tmp}/rb{i}", batch_size=batch))
        mixed = mixed_buffer(*buffers, demo_fraction=0.5, batch_size=batch)
        for _ in range(3):
            mixed.sample()
        GatherFrames.forward = timed_forward
        try:
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                td = mixed.sample()
                times.append(time.perf_counter() - t)
        finally:
            GatherFrames.forward = forward
    keys = sorted(k for k in td.keys() if k in (K.PIXELS_HISTORY, K.FUTURE_PIXELS, K.TRACKS, K.ACTION_CHUNK))
    return {"ms": statistics.median(times) * 1e3, "gather_ms": gather["s"] / repeats * 1e3, "keys": keys}


# ----------------------------------------------------------------------------------- driver
def parse_arm(text: str) -> dict:
    """``name=tree`` or ``name=tree:{json TrainConfig options}``."""
    name, _, rest = text.partition("=")
    tree, _, opts = rest.partition(":")
    if not name or not tree:
        raise argparse.ArgumentTypeError(f"--arm {text!r}: expected name=tree[:json]")
    return {"name": name, "tree": os.path.abspath(tree), "train": json.loads(opts) if opts else {}}


def commit_of(tree: str) -> str:
    try:
        rev = subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", tree, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "?"


def launch(arm: dict, args, steps: int, seed: int = 0, profile: bool = False) -> dict:
    spec = {"threads": args.threads, "batch": args.batch, "steps": steps, "seed": seed, "warmup": args.warmup,
            "action_free": args.action_free, "train": arm["train"], "profile": profile}
    env = {**os.environ, "PYTHONPATH": arm["tree"]}
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", json.dumps(spec)], env=env,
                         capture_output=True, text=True, timeout=args.timeout)
    if out.returncode != 0:
        raise RuntimeError(f"arm {arm['name']} failed (rc {out.returncode}):\n{out.stderr[-3000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if not res["jopat_rl"].startswith(arm["tree"]):
        raise RuntimeError(f"arm {arm['name']}: imported {res['jopat_rl']}, not the tree {arm['tree']}")
    return res


def abba(arms: list, rep: int) -> list:
    return arms if rep % 2 == 0 else arms[::-1]


def spread(xs) -> str:
    return f"{statistics.median(xs):.2f} ({min(xs):.2f}-{max(xs):.2f})"


def relative_difference(a: list, b: list) -> tuple[int, float]:
    """(steps with bitwise-equal losses, max |a - b| / |a|)."""
    same = sum(x == y for x, y in zip(a, b))
    return same, max(abs(x - y) / max(abs(x), 1e-12) for x, y in zip(a, b))


def profile_table(arms: list, args) -> list[str]:
    """Median ms per step of each phase (:data:`PHASES`), one profiled run per arm."""
    runs = {}
    for arm in arms:
        res = launch(arm, args, args.warmup + args.steps + 1, profile=True)
        steps = res["phases"][args.warmup:]
        total = statistics.median(res["step_wall"][args.warmup:])
        med = {label: statistics.median(s.get(label, 0.0) for s in steps) for _, _, label in PHASES}
        med["other"] = max(0.0, total - sum(med[k] for k in TOP_LEVEL))
        med["step"] = total
        runs[arm["name"]] = med
    data = profile_data(args.batch)
    labels = [label for _, _, label in PHASES] + ["other", "step"]
    out = ["", "Where a step's time goes (phase timers, median ms per step of one run per arm; "
               "indented rows are part of 'forward + loss')", "",
           "| phase | " + " | ".join(f"{n} ms | %" for n in runs) + " |",
           "|---|" + "---|---|" * len(runs)]
    for label in labels:
        cells = " | ".join(f"{m[label] * 1e3:.1f} | {100 * m[label] / m['step']:.0f}%" for m in runs.values())
        out.append(f"| {label.replace('  ', '- ')} | {cells} |")
    out += ["", f"Data path (this tree), not in the steps above: mixed_buffer.sample() of {args.batch} windows "
                f"({', '.join(data['keys'])}, ...): {data['ms']:.2f} ms per batch, of which GatherFrames "
                f"{data['gather_ms']:.2f} ms."]
    return out


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--arm", action="append", type=parse_arm, default=None,
                   help="name=tree[:json TrainConfig options]; the first arm is the reference of the ratios")
    p.add_argument("--reps", type=int, default=4)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--steps", type=int, default=30, help="timed steps per run")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--action-free", action=argparse.BooleanOptionalAction, default=True,
                   help="every second sample action-free (default), as in a mixed batch")
    p.add_argument("--equivalence", type=int, default=0, help="steps of the same-seed loss comparison (0: skip)")
    p.add_argument("--final-steps", type=int, default=0, help="steps of the final-loss comparison (0: skip)")
    p.add_argument("--profile", action="store_true",
                   help="also one run per arm with phase timers, and the data path's cost per batch")
    p.add_argument("--timeout", type=float, default=1800.0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(run_worker(json.loads(args.worker))))
        return ""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_sampling import emit, load_average, machine_info

    arms = args.arm or [parse_arm("old=/work/wt-a8a"), parse_arm(f"new={os.getcwd()}")]
    cmd = "python benchmarks/bench_train_speedup.py " + " ".join(sys.argv[1:] if argv is None else argv)
    import torch

    torch.set_num_threads(args.threads)
    lines = [
        f"command: `{cmd}`",
        f"machine: {machine_info('cpu')}",
        f"date: {datetime.datetime.now().isoformat(timespec='seconds')}; load average at start: {load_average()}",
        f"preset tiny, batch {args.batch} ({'every second sample action-free' if args.action_free else 'all labelled'}), "
        f"{args.threads} thread(s), {args.warmup} warm-up + {args.steps} timed steps per run, {args.reps} repetitions (ABBA)",
        "arms: " + "; ".join(f"{a['name']} = {a['tree']} @ {commit_of(a['tree'])} {json.dumps(a['train'])}" for a in arms),
    ]
    print("\n".join(lines), file=sys.stderr, flush=True)
    wall = {a["name"]: [] for a in arms}
    cpu = {a["name"]: [] for a in arms}
    warm = {a["name"]: [] for a in arms}
    for rep in range(args.reps):
        for arm in abba(arms, rep):
            res = launch(arm, args, args.warmup + args.steps + 1)
            wall[arm["name"]].append(statistics.median(res["step_wall"][args.warmup:]))
            cpu[arm["name"]].append(statistics.median(res["step_cpu"][args.warmup:]))
            warm[arm["name"]].append(res["warmup_s"])
            print(f"  rep {rep} {arm['name']}: {1 / wall[arm['name']][-1]:.2f} steps/s "
                  f"(load {load_average()})", file=sys.stderr, flush=True)
    ref = arms[0]["name"]
    lines += [f"load average at end: {load_average()}", "",
              "| arm | steps/s, median of reps (min-max) | step ms (wall) | step ms (CPU time) "
              f"| speed-up vs {ref}, paired per rep: wall | CPU time | warm-up s (incl. compile) |",
              "|---|---|---|---|---|---|---|"]
    for arm in arms:
        n = arm["name"]
        ratio_w = [r / x for r, x in zip(wall[ref], wall[n])]
        ratio_c = [r / x for r, x in zip(cpu[ref], cpu[n])]
        lines.append(f"| {n} | {spread([1 / x for x in wall[n]])} | {statistics.median(wall[n]) * 1e3:.1f} "
                     f"| {statistics.median(cpu[n]) * 1e3:.1f} | {spread(ratio_w)}x | {spread(ratio_c)}x "
                     f"| {statistics.median(warm[n]):.1f} |")
    if args.profile:
        lines += profile_table(arms, args)
    if args.equivalence:
        runs = {a["name"]: launch(a, args, args.equivalence)["losses"] for a in arms}
        lines += ["", f"Same seed, {args.equivalence} steps: per-step loss against {ref}", "",
                  "| arm | bitwise-equal steps | max relative difference |", "|---|---|---|"]
        for n, losses in runs.items():
            same, rel = relative_difference(runs[ref], losses)
            lines.append(f"| {n} | {same} / {len(losses)} | {rel:.2e} |")
    if args.final_steps:
        k = args.final_steps
        tail = max(1, k // 5)
        finals = {a["name"]: launch(a, args, k)["losses"] for a in arms}
        finals[f"{ref} (seed 1)"] = launch(arms[0], args, k, seed=1)["losses"]
        lines += ["", f"{k}-step training, mean loss of the last {tail} steps (the seed-1 row is the seed-to-seed noise)",
                  "", f"| arm | final loss | relative difference vs {ref} |", "|---|---|---|"]
        base = statistics.fmean(finals[ref][-tail:])
        for n, losses in finals.items():
            m = statistics.fmean(losses[-tail:])
            lines.append(f"| {n} | {m:.4f} | {(m - base) / base:+.2%} |")
    out = "\n".join(lines) + "\n"
    return emit(out, args.out)


if __name__ == "__main__":
    main()

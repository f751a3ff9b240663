"""Evaluation throughput of the parallel evaluator: env steps/s and episodes/min, 1 and 2 workers,
batched against unbatched policy inference, Meta-World and LIBERO, in one run (ratios to 1 worker unbatched).

    MUJOCO_GL=egl python benchmarks/bench_eval_scaling.py [--envs metaworld libero] [--episodes 6]
        [--metaworld-steps 40] [--libero-steps 30] [--size 64] [--workers 1 2]

The policy is an untrained tiny JOPAT model (``JOPATConfig.tiny(depth=1)``, receding horizon: replanning every
``executed_prefix`` = 8 steps, per-episode noise) on the main process's CPU, so no episode succeeds and every
episode runs exactly its step limit: throughput is the simulators' plus the policy's, not the policy's skill.

Numbers are steady state: each worker's first episode (worker start, env build, warm-up) is left out.
With W workers and N episodes of L steps each, all episodes end in W-wide waves; the window runs from the
W-th finish to the last, and holds the ``N - W`` later episodes: steps/s = ``(N - W) * L / window`` and
episodes/min = ``60 * (N - W) / window``. A LIBERO episode also has its reset (the init state plus 10 settle
steps), which the window includes, as the protocol does. The wall time of the whole run (worker starts and
env builds included) is printed too.
"""

from __future__ import annotations

import argparse
import os
import time
from functools import partial

os.environ.setdefault("MUJOCO_GL", "egl")


def _setups(size: int, mw_steps: int, lb_steps: int) -> dict:
    from jopat_rl import JOPATConfig
    from jopat_rl.envs.libero import libero_instruction
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.evaluation import libero_init_state, seed_episode

    def metaworld():
        cfg = JOPATConfig.tiny(depth=1, image_size=size)
        return cfg, partial(make_metaworld_env, image_size=size, frame_history=2), seed_episode, "push-v3", mw_steps

    def libero():
        from recipes.evaluate.utils import LiberoFactory

        cfg = JOPATConfig.tiny(depth=1, image_size=size, action_dim=7, task_conditioning="embedding",
                               task_names=(libero_instruction("libero_spatial", 0),))
        return cfg, LiberoFactory(cfg, lb_steps), libero_init_state, "libero_spatial:0", lb_steps

    return {"metaworld": metaworld, "libero": libero}


def run_one(policy, factory, begin, task, steps, episodes, workers, batched, preload):
    from jopat_rl.evaluation import episode_specs, evaluate

    log = f"/tmp/bench_eval_scaling_{os.getpid()}_{time.time_ns()}.jsonl"
    specs = episode_specs([task], [0], episodes, steps)
    t0 = time.perf_counter()
    evaluate(policy, factory, specs, num_workers=workers, batched=batched, begin_episode=begin,
             results_path=log, progress=False, preload=preload)
    wall = time.perf_counter() - t0
    from jopat_rl.evaluation.episode_log import EpisodeLog

    recs = sorted(EpisodeLog(log).read(), key=lambda r: r["finished_at"])
    os.remove(log)
    assert all(r["length"] == steps and not r["fault"] for r in recs), [(r["length"], r["fault"]) for r in recs]
    window = recs[-1]["finished_at"] - recs[workers - 1]["finished_at"]
    later = episodes - workers
    return {"steps_s": later * steps / window, "eps_min": 60 * later / window, "wall": wall}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="*", default=["metaworld", "libero"])
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--metaworld-steps", type=int, default=40)
    p.add_argument("--libero-steps", type=int, default=30)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    args = p.parse_args(argv)
    import torch

    from jopat_rl.modules import JOPATWorldModel, make_jopat_policy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    if args.episodes < 2 * max(args.workers):
        raise SystemExit(f"--episodes must be >= 2 x the largest worker count, got {args.episodes}")
    print(f"load average at start: {os.getloadavg()}")
    setups = _setups(args.size, args.metaworld_steps, args.libero_steps)
    for name in args.envs:
        cfg, factory, begin, task, steps = setups[name]()
        policy = make_jopat_policy(JOPATWorldModel(cfg).eval(), seed=0)
        preload = ["jopat_rl.envs.metaworld"] if name == "metaworld" else ["jopat_rl.envs.libero"]
        base = None
        for workers in args.workers:
            for batched in (False, True):
                r = run_one(policy, factory, begin, task, steps, args.episodes, workers, batched, preload)
                base = base or r
                print(f"{name:9s} {size_note(args.size)} workers={workers} {'batched  ' if batched else 'unbatched'} "
                      f"{r['steps_s']:7.2f} steps/s ({r['steps_s'] / base['steps_s']:.2f}x)  "
                      f"{r['eps_min']:6.2f} episodes/min  (L={steps}, {args.episodes} episodes, "
                      f"wall {r['wall']:.1f} s)", flush=True)
    print(f"load average at end: {os.getloadavg()}")


def size_note(size: int) -> str:
    return f"{size}x{size}"


if __name__ == "__main__":
    main()

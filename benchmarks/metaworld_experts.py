"""Success rate of Meta-World's scripted experts vs a random policy through jopat-rl's env wrapper
and the collector-based :func:`jopat_rl.evaluation.evaluate`.

    MUJOCO_GL=egl python benchmarks/metaworld_experts.py --episodes 10 --seeds 0 1 [--pixels]

``--pixels`` renders the 224x224 corner camera on every step (same success, slower).
"""

from __future__ import annotations

import argparse
import os
import time
from functools import partial

os.environ.setdefault("MUJOCO_GL", "egl")

TASKS = ["reach-v3", "push-v3", "drawer-open-v3", "button-press-v3", "door-open-v3"]


def main(argv=None):
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.evaluation import evaluate
    from jopat_rl.experts import make_metaworld_expert

    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=10, help="episodes per seed and task")
    p.add_argument("--seeds", type=int, nargs="*", default=[0, 1])
    p.add_argument("--random-episodes", type=int, default=4)
    p.add_argument("--pixels", action="store_true")
    p.add_argument("--tasks", nargs="*", default=TASKS)
    args = p.parse_args(argv)
    factory = partial(make_metaworld_env, pixels=args.pixels)
    t0 = time.perf_counter()
    expert = evaluate({t: make_metaworld_expert(t) for t in args.tasks}, factory, episodes=args.episodes,
                      seeds=args.seeds)
    print("## scripted expert\n" + expert.table())
    rand = evaluate("random", factory, episodes=args.random_episodes, seeds=args.seeds, tasks=args.tasks)
    print("\n## random policy\n" + rand.table())
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()

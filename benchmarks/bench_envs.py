"""Env steps per second with rendering at 224x224, random actions, one env, one process.

    MUJOCO_GL=egl python benchmarks/bench_envs.py [--steps 200] [--size 224] [--envs metaworld so101 ...]

Prints one line per env: steps/s with fast rendering (the default) and, with
``--quality``, also with MuJoCo's default quality (shadows, reflections, MSAA).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402


def _factories(size: int, fast: bool):
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.envs.so101 import make_so101_env
    from jopat_rl.envs.so101_robot import SimSO101Robot, SO101RobotEnv

    out = {
        "metaworld": lambda: make_metaworld_env("push-v3", image_size=size, fast_render=fast),
        "metaworld-state": lambda: make_metaworld_env("push-v3", pixels=False),
        "so101": lambda: make_so101_env(image_size=size, fast_render=fast),
        "so101-robot": lambda: SO101RobotEnv(SimSO101Robot(image_size=size, fast_render=fast), action_mode="ee_delta",
                                             image_size=size, reset_fn=lambda r: r.reset_scene()),
    }

    def libero():
        from jopat_rl.envs.libero import make_libero_env

        return make_libero_env("libero_spatial", 0, image_size=size, frame_history=0)

    out["libero"] = libero
    return out


def bench(make, steps: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    env = make()
    build = time.perf_counter() - t0
    env.reset()
    env.rollout(5, break_when_any_done=False)  # warm-up (renderer, caches)
    t0 = time.perf_counter()
    td = env.rollout(steps, break_when_any_done=False)
    dt = time.perf_counter() - t0
    assert td.shape[0] == steps
    env.close()
    return steps / dt, build


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--envs", nargs="*", default=["metaworld", "metaworld-state", "so101", "so101-robot", "libero"])
    p.add_argument("--quality", action="store_true", help="also measure with shadows/reflections/MSAA on")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print(f"# {args.steps} random-action steps per env, image {args.size}x{args.size}, torch threads=1")
    for fast in ([True, False] if args.quality else [True]):
        facts = _factories(args.size, fast)
        for name in args.envs:
            if name == "metaworld-state" and not fast:
                continue
            try:
                sps, build = bench(facts[name], args.steps)
            except ImportError as err:
                print(f"{name:16s} skipped ({err})")
                continue
            print(f"{name:16s} render={'fast' if fast else 'quality':7s} {sps:8.1f} steps/s   (build {build:.1f} s)",
                  flush=True)


if __name__ == "__main__":
    main()

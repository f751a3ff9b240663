"""Where a LIBERO step's time goes (physics, controller, rendering per camera, the rest, the policy), and the
speed-up of ``make_libero_env``'s render-skipping defaults over LIBERO's own rendering, in one run.

    MUJOCO_GL=egl python benchmarks/bench_libero_step.py [--steps 24] [--episodes 2] [--size 128] [--paper]
        [--probes] [--json PATH]

Two envs of ``libero_spatial`` task 0 are built and run episode by episode in turn (so machine load hits both
alike), with the same seed, init state and policy:

* ``libero``: LIBERO's path, ``render_unused_cameras=True, render_discarded_frames=True`` with the wrist camera
  exposed: two cameras rendered at every sim step LIBERO renders at (the platform notes' "two 128x128
  cameras");
* ``defaults``: ``make_libero_env``'s defaults, agent view only: the wrist camera is not rendered and a reset
  renders only its last settle step. The frames are bitwise LIBERO's (``tests/test_libero_render.py``).

The policy is a *tiny* JOPAT (``JOPATConfig.tiny`` at the env's frame size, 7-d actions, learned task
embedding, random weights): its time is that of a small network, not the paper's. ``--paper`` also times one
full sample of the ``paper_architecture()`` stand-in at 224x224 (random weights, pooled-pixel latent).

``--probes`` adds the measurements behind ``docs/envs.md``'s "not offered" and its fixture caveat: the anatomy
of one render (``mjv_updateScene``, ``mjr_render`` with and without reflections, ``mjr_readPixels``; the
scene's mesh vertex count), how far a reset moves the fixtures (not in the flattened state), and
``env_kwargs={"hard_reset": False}`` (reset time, and whether 3 episodes match LIBERO's states and frames).

Timings are exclusive (a ``sim.forward`` inside the controller counts as physics, not twice) and come from
wrapping robosuite's ``MjSim.step``/``forward``/``render`` and ``RobotEnv._pre_action`` for the run; "the
rest" is the env step's wall time minus those: robosuite's observables and success check, torchrl's
``LiberoWrapper`` and the transforms. The numbers are in ``docs/performance.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

WRIST = "robot0_eye_in_hand"


class Clock:
    """Exclusive wall time per label: time inside a nested timed call goes to the inner label only."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.calls = defaultdict(int)
        self._stack = []

    def wrap(self, fn, label):
        clock = self

        def timed(*args, **kwargs):
            name = label(args, kwargs) if callable(label) else label
            clock._stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                inner = clock._stack.pop()
                clock.seconds[name] += dt - inner
                clock.calls[name] += 1
                if clock._stack:
                    clock._stack[-1] += dt
        return timed

    def snapshot(self):
        return dict(self.seconds), dict(self.calls)


@contextmanager
def instrumented(clock: Clock):
    """Time robosuite's physics, controller and renders (class-level wrappers, removed on exit)."""
    from robosuite.environments.robot_env import RobotEnv
    from robosuite.utils.binding_utils import MjSim

    patches = [(MjSim, "step", "physics"), (MjSim, "forward", "physics"), (RobotEnv, "_pre_action", "controller"),
               (MjSim, "render", lambda a, k: f"render {k.get('camera_name')}")]
    saved = [(cls, name, cls.__dict__[name]) for cls, name, _ in patches]
    for cls, name, label in patches:
        setattr(cls, name, clock.wrap(cls.__dict__[name], label))
    try:
        yield clock
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)


def _diff(after, before):
    return {k: after[k] - before.get(k, 0) for k in after if after[k] - before.get(k, 0)}


def build(variant: str, size: int, cfg):
    from jopat_rl.envs.libero import make_libero_env

    libero = variant == "libero"
    return make_libero_env("libero_spatial", 0, image_size=size, init_state_mode="cycle", config=cfg,
                           render_unused_cameras=libero, render_discarded_frames=libero,
                           wrist_camera=WRIST if libero else None)


def run_episode(env, policy, steps: int, clock: Clock, seed: int) -> dict:
    """One reset and ``steps`` policy steps; seconds per phase and per label."""
    np.random.seed(seed)  # the fixtures' poses (sampled at the reset)
    torch.manual_seed(seed)
    out = {}
    s0, c0 = clock.snapshot()
    t0 = time.perf_counter()
    td = env.reset()
    out["reset_s"] = time.perf_counter() - t0
    s1, c1 = clock.snapshot()
    out["reset_parts"], out["reset_calls"] = _diff(s1, s0), _diff(c1, c0)
    policy_s = env_s = 0.0
    frames = []
    with torch.no_grad():
        for _ in range(steps):
            t0 = time.perf_counter()
            td = policy(td)
            t1 = time.perf_counter()
            td = env.step(td)
            env_s += time.perf_counter() - t1
            policy_s += t1 - t0
            frames.append(td["next", "pixels"])
            from torchrl.envs.utils import step_mdp

            td = step_mdp(td)
    s2, c2 = clock.snapshot()
    out.update(step_s=env_s, policy_s=policy_s, step_parts=_diff(s2, s1), step_calls=_diff(c2, c1),
               frames=torch.stack(frames))
    return out


def time_full_sample(cfg, td, reps: int = 1) -> float:
    """Seconds of one full JOPAT sample (``JOPATActor``, no receding-horizon cache) on ``td``."""
    from jopat_rl.modules import JOPATWorldModel
    from jopat_rl.modules.policy import JOPATActor

    actor = JOPATActor(JOPATWorldModel(cfg).eval(), seed=0)
    with torch.no_grad():
        actor(td.clone())  # first call: lazy set-up
        t0 = time.perf_counter()
        for _ in range(reps):
            actor(td.clone())
    return (time.perf_counter() - t0) / reps


def render_anatomy(env, size: int, reps: int = 5) -> list[str]:
    """ms of each stage of one agent-view render at the env's current state, reflections on and off."""
    import mujoco
    from OpenGL import GL

    from jopat_rl.envs.libero import libero_control_env

    sim = libero_control_env(env).sim
    m, d, ctx = sim.model._model, sim.data._data, sim._render_context_offscreen
    cam = mujoco.MjvCamera()
    cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA,
                                                                                   "agentview")
    rect, rgb = mujoco.MjrRect(0, 0, size, size), np.empty((size, size, 3), np.uint8)

    def ms(fn):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        return (time.perf_counter() - t0) / reps * 1e3

    update = ms(lambda: mujoco.mjv_updateScene(m, d, ctx.vopt, ctx.pert, cam, mujoco.mjtCatBit.mjCAT_ALL, ctx.scn))
    render = ms(lambda: (mujoco.mjr_render(rect, ctx.scn, ctx.con), GL.glFinish()))
    read = ms(lambda: mujoco.mjr_readPixels(rgb, None, rect, ctx.con))
    mujoco.mjr_render(rect, ctx.scn, ctx.con)
    mujoco.mjr_readPixels(rgb, None, rect, ctx.con)
    with_refl = rgb.copy()
    flag = mujoco.mjtRndFlag.mjRND_REFLECTION
    ctx.scn.flags[flag] = 0
    try:
        no_refl = ms(lambda: (mujoco.mjr_render(rect, ctx.scn, ctx.con), GL.glFinish()))
        mujoco.mjr_readPixels(rgb, None, rect, ctx.con)
    finally:
        ctx.scn.flags[flag] = 1
    changed = int((rgb != with_refl).sum())
    renderer = GL.glGetString(GL.GL_RENDERER).decode()
    return [f"one {size}x{size} agent-view render ({renderer}; {m.nmeshvert} mesh vertices, {ctx.scn.ngeom} "
            f"visible geoms, MSAA {m.vis.quality.offsamples}x, offscreen buffer {ctx.con.offWidth}x"
            f"{ctx.con.offHeight}): mjv_updateScene {update:.2f} ms, mjr_render {render:.0f} ms (reflections off: "
            f"{no_refl:.0f} ms, {changed} of {rgb.size} values change), mjr_readPixels {read:.2f} ms"]


def fixture_probe(env) -> list[str]:
    """The same flattened state after resets with two seeds: how far the fixtures moved, how many values differ."""
    from jopat_rl.envs.libero import libero_control_env, replay_states

    ctrl = libero_control_env(env)
    np.random.seed(0)
    env.reset()
    state, pos0 = ctrl.get_sim_state(), np.array(ctrl.sim.model.body_pos)
    first = replay_states(env, state[None])["pixels"]
    np.random.seed(1)
    env.reset()
    moved = float(np.abs(np.array(ctrl.sim.model.body_pos) - pos0).max())
    again = replay_states(env, state[None])["pixels"]
    return [f"fixtures: the same state after resets with seeds 0 and 1: body_pos moved up to {moved * 1e3:.1f} mm, "
            f"{int((first != again).sum())} of {first.numel()} frame values differ"]


def soft_reset_probe(size: int, episodes: int = 3) -> list[str]:
    """``hard_reset=False`` against LIBERO's hard reset: reset seconds and equality of states and frames."""
    from jopat_rl.envs.libero import make_libero_env

    action = torch.tensor([0.3, -0.2, 0.1, 0.0, 0.0, 0.1, -1.0])
    envs = [make_libero_env("libero_spatial", 0, image_size=size, frame_history=0, env_kwargs=kw)
            for kw in ({}, {"hard_reset": False})]
    out = []
    try:
        for ep in range(episodes):
            res = []
            for env in envs:
                np.random.seed(ep)
                t0 = time.perf_counter()
                td = env.reset()
                dt = time.perf_counter() - t0
                pix, st = [td["pixels"]], [td["state"]]
                for _ in range(5):
                    td = env.step(td.set("action", action))["next"]
                    pix.append(td["pixels"])
                    st.append(td["state"])
                res.append((dt, torch.stack(pix), torch.stack(st)))
            (t_h, p_h, s_h), (t_s, p_s, s_s) = res
            out.append(f"hard_reset=False, episode {ep}: reset {t_h:.2f} -> {t_s:.2f} s ({t_h / t_s:.1f}x); states "
                       f"equal {torch.equal(s_h, s_s)}, frames equal {torch.equal(p_h, p_s)} "
                       f"({int((p_h != p_s).sum())} values differ)")
    finally:
        for env in envs:
            env.close()
    return out


def _commit() -> str:
    try:
        root = Path(__file__).resolve().parents[1]
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def table(variant: str, eps: list, steps: int) -> list[str]:
    n = steps * len(eps)
    step = sum(e["step_s"] for e in eps) / n
    policy = sum(e["policy_s"] for e in eps) / n
    parts = defaultdict(float)
    for e in eps:
        for k, v in e["step_parts"].items():
            parts[k] += v / n
    calls = defaultdict(float)
    for e in eps:
        for k, v in e["step_calls"].items():
            calls[k] += v / n
    rest = step - sum(parts.values())
    total = step + policy
    rows = [f"{variant}: {1 / total:.2f} steps/s with the policy, {1 / step:.2f} env only "
            f"({n} steps over {len(eps)} episodes)",
            "| part | ms / step | share of step+policy | calls / step |", "|---|---:|---:|---:|"]
    order = ["physics", "controller"] + sorted(k for k in parts if k.startswith("render"))
    for k in order:
        if k in parts:
            rows.append(f"| {k} | {parts[k] * 1e3:.1f} | {parts[k] / total:.0%} | {calls[k]:.0f} |")
    rows.append(f"| rest of the env step (observables, success, torchrl, transforms) | {rest * 1e3:.1f} | "
                f"{rest / total:.0%} | |")
    rows.append(f"| policy (tiny JOPAT, amortised over its replans) | {policy * 1e3:.1f} | {policy / total:.0%} | |")
    rows.append(f"| total | {total * 1e3:.1f} | 100% | |")
    reset = sum(e["reset_s"] for e in eps) / len(eps)
    rparts = defaultdict(float)
    for e in eps:
        for k, v in e["reset_parts"].items():
            rparts[k] += v / len(eps)
    rcalls = defaultdict(float)
    for e in eps:
        for k, v in e["reset_calls"].items():
            rcalls[k] += v / len(eps)
    rrest = reset - sum(rparts.values())
    rows.append(f"reset (hard reset + init state + 10 settle steps): {reset:.2f} s; "
                + ", ".join(f"{k} {rparts[k]:.2f} s ({rcalls[k]:.0f} calls)" for k in sorted(rparts))
                + f", rest (model reload, GL context, observables) {rrest:.2f} s")
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=24, help="policy steps per episode (3 replans of 8)")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--size", type=int, default=128, help="frame size (LIBERO's datasets: 128)")
    p.add_argument("--paper", action="store_true", help="also one full sample of paper_architecture() at 224")
    p.add_argument("--probes", action="store_true", help="also the render anatomy and the hard_reset=False probe")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # the shared 2-core machine: more threads oversubscribe it

    from jopat_rl.config import JOPATConfig
    from jopat_rl.envs.libero import libero_instruction
    from jopat_rl.modules import JOPATWorldModel, make_jopat_policy

    task = libero_instruction("libero_spatial", 0)
    cfg = JOPATConfig.tiny(image_size=args.size, action_dim=7, task_conditioning="embedding", task_names=[task])
    load0 = os.getloadavg()
    clock = Clock()
    t_build = {}
    envs = {}
    with instrumented(clock):
        for v in ("libero", "defaults"):
            t0 = time.perf_counter()
            envs[v] = build(v, args.size, cfg)
            t_build[v] = time.perf_counter() - t0
        model = JOPATWorldModel(cfg).eval()
        results = {v: [] for v in envs}
        for ep in range(args.episodes):
            for v, env in envs.items():
                results[v].append(run_episode(env, make_jopat_policy(model, seed=ep), args.steps, clock, seed=ep))
    same = all(torch.equal(a["frames"], b["frames"]) for a, b in zip(results["libero"], results["defaults"]))
    load1 = os.getloadavg()

    lines = [f"commit {_commit()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
             f"load average {load0[0]:.2f} at start, {load1[0]:.2f} at end; torch threads 1; "
             f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}",
             "command: " + " ".join(["python", *sys.argv]),
             f"env build: libero {t_build['libero']:.1f} s, defaults {t_build['defaults']:.1f} s"]
    for v in envs:
        lines += [""] + table(v, results[v], args.steps)
    n = args.steps * args.episodes
    step = {v: sum(e["step_s"] for e in results[v]) / n for v in envs}
    reset = {v: sum(e["reset_s"] for e in results[v]) / args.episodes for v in envs}
    lines += ["", f"speed-up of the defaults (same run): env step {step['libero'] / step['defaults']:.2f}x "
              f"({step['libero'] * 1e3:.0f} -> {step['defaults'] * 1e3:.0f} ms), reset "
              f"{reset['libero'] / reset['defaults']:.2f}x ({reset['libero']:.2f} -> {reset['defaults']:.2f} s); "
              f"agent-view frames bitwise equal in every step: {same}"]
    for steps_ep, name in ((220, "libero_spatial"), (520, "libero_10")):
        ep = {v: reset[v] + steps_ep * step[v] for v in envs}
        lines.append(f"projected env time of one {steps_ep}-step {name} episode: {ep['libero']:.0f} s -> "
                     f"{ep['defaults']:.0f} s ({ep['libero'] / ep['defaults']:.2f}x)")
    td = None
    if args.paper:
        env = envs["defaults"]
        np.random.seed(0)
        td = env.reset()
        tiny_s = time_full_sample(cfg, td)
        big = JOPATConfig.paper_architecture(task_conditioning="embedding", task_names=[task])
        big_td = td.clone()
        hist = td["pixels_history"].float()
        big_td["pixels_history"] = torch.nn.functional.interpolate(
            hist, size=(big.image_size, big.image_size), mode="bilinear").round().clamp(0, 255).to(torch.uint8)
        paper_s = time_full_sample(big, big_td)
        lines.append(f"one full sample (every {cfg.executed_prefix} steps): tiny {tiny_s * 1e3:.0f} ms at "
                     f"{args.size}; paper_architecture() stand-in {paper_s:.2f} s at {big.image_size} "
                     f"({big.num_inference_steps} DDIM steps), {paper_s / big.executed_prefix * 1e3:.0f} ms "
                     "per env step amortised")
    if args.probes:
        np.random.seed(0)
        envs["defaults"].reset()
        lines += render_anatomy(envs["defaults"], args.size)
        lines += fixture_probe(envs["defaults"])
    for env in envs.values():
        env.close()
    if args.probes:
        lines += soft_reset_probe(args.size)
    print("\n".join(lines))
    if args.json is not None:
        from jopat_rl.atomic import atomic_write

        payload = {"lines": lines, "step_s": step, "reset_s": reset, "frames_equal": same,
                   "episodes": {v: [{k: val for k, val in e.items() if k != "frames"} for e in results[v]]
                                for v in envs}}
        with atomic_write(args.json, "w") as f:
            json.dump(payload, f, indent=1)


if __name__ == "__main__":
    main()

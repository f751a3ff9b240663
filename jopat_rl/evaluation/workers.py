"""The simulator worker processes of :func:`~jopat_rl.evaluation.evaluate`: one env per process, on command.

Why our own pool instead of torchrl's ``ParallelEnv``: ``ParallelEnv`` steps its workers in lockstep as one
batched env and cannot replace one dead worker: a segfault in one simulator takes the whole batch (and the
evaluation) down, and every env must reset together. Here each worker is a process owning its envs (built
from a picklable ``env_factory(task=..., seed=...)``, cached per (task, seed), so LIBERO's 6-10 s
construction is paid once per worker and task, and the next init state is a reset); it steps on command and
returns the policy's inputs. A worker that dies (segfault, ``os._exit``, OOM kill) is replaced by a fresh
process (:meth:`Worker.restart`); a step that raises or goes unstable inside a worker is caught there by
:class:`~jopat_rl.envs.fault_guard.FaultGuard` and reported as a fault.
"""

from __future__ import annotations

import traceback

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp

from jopat_rl.envs.fault_guard import FAULT_CODE, FAULT_REASONS, FaultGuard
from jopat_rl.evaluation.episodes import EpisodeSpec
from jopat_rl.keys import ACTION, SUCCESS

__all__ = ["Worker"]


def _pack(td: TensorDictBase, keys) -> dict:
    return {k: td.get(k).detach().cpu().numpy() for k in keys if k in td.keys(True)}


def _worker_main(conn, env_factory, begin_episode, obs_keys, fault_tolerant: bool, max_cached_envs: int) -> None:
    """Serve ``("reset", spec)``, ``("step", action)`` and ``("close", None)`` over ``conn``.

    Replies ``("ok", obs, info)``, ``("fault", reason)`` (the step or reset raised) or ``("build_error", tb)``
    (the factory itself failed: a configuration error, raised in the main process)."""
    torch.set_num_threads(1)  # one core per simulator; the policy runs in the main process
    envs: dict = {}  # (task, seed) -> (env as stepped, env as built), most recently used last
    env = current = None
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, OSError):
            break
        if cmd == "close":
            break
        try:
            if cmd == "reset":
                spec: EpisodeSpec = arg
                key = (spec.task, spec.seed)
                if key not in envs:
                    kwargs = {"seed": spec.seed} if spec.task is None else {"task": spec.task, "seed": spec.seed}
                    try:
                        built = env_factory(**kwargs)
                    except Exception:  # noqa: BLE001 - reported to the main process, which raises it
                        conn.send(("build_error", traceback.format_exc()))
                        continue
                    envs[key] = (FaultGuard(built) if fault_tolerant else built, built)
                    while len(envs) > max_cached_envs:  # LIBERO envs are large: keep a few per worker
                        old = envs.pop(next(iter(envs)))[0]
                        old.close()
                envs[key] = envs.pop(key)
                env, built = envs[key]
                begin_episode(built, spec)
                current = env.reset()
                conn.send(("ok", _pack(current, obs_keys), {"done": False, "success": False, "reward": 0.0}))
            elif cmd == "step":
                current.set(ACTION, torch.as_tensor(arg, dtype=env.action_spec.dtype))
                out = env.step(current)
                nxt = out.get("next")
                info = {"done": bool(nxt.get("done").any()),
                        "success": bool(nxt.get(SUCCESS).any()) if SUCCESS in nxt.keys() else False,
                        "reward": float(nxt.get("reward").sum()) if "reward" in nxt.keys() else 0.0}
                code = int(nxt.get(FAULT_CODE).max()) if FAULT_CODE in nxt.keys() else 0
                if code:
                    faults = getattr(env, "faults", [])
                    info["fault"] = faults[-1]["reason"] if faults else FAULT_REASONS.get(code, f"fault {code}")
                current = step_mdp(out, keep_other=True)
                conn.send(("ok", _pack(current, obs_keys), info))
            else:
                raise ValueError(f"unknown worker command {cmd!r}")
        except Exception as err:  # noqa: BLE001 - an env error ends this episode as a fault, not the run
            conn.send(("fault", f"{type(err).__name__} in {cmd}: {err}"))
    for e, _ in envs.values():
        try:
            e.close()
        except Exception:  # noqa: BLE001 - closing a broken env must not hide the results
            pass
    conn.close()


class Worker:
    """One env process and its pipe; :meth:`restart` replaces a dead one."""

    def __init__(self, ctx, args, index: int):
        self.ctx, self.args, self.index = ctx, args, index
        self.restarts = 0
        self._start()

    def _start(self):
        self.conn, child = self.ctx.Pipe()
        self.proc = self.ctx.Process(target=_worker_main, args=(child, *self.args), daemon=True,
                                     name=f"jopat-eval-worker-{self.index}")
        self.proc.start()
        child.close()

    def send(self, msg) -> bool:
        try:
            self.conn.send(msg)
            return True
        except (BrokenPipeError, EOFError, OSError):
            return False

    def death(self):
        """The ``("crash", reason)`` reply of a worker whose pipe closed or whose process died."""
        self.proc.join(5)
        return ("crash", f"worker process died (exit code {self.proc.exitcode})")

    def restart(self):
        self.close(force=True)
        self.restarts += 1
        self._start()

    def close(self, force: bool = False):
        if not force and self.proc.is_alive():
            self.send(("close", None))
            self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
        self.conn.close()

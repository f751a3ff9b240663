"""Evaluation at benchmark scale: N simulator worker processes, one batched policy, resumable and crash-tolerant.

:func:`evaluate_parallel` runs a list of :class:`EpisodeSpec` (task, seed, episode index, step limit) on
``num_workers`` env processes and returns an :class:`~jopat_rl.evaluation.results.EvalReport`.

Why our own pool instead of torchrl's ``ParallelEnv``: ``ParallelEnv`` steps its workers in lockstep as one
batched env and cannot replace one dead worker: a segfault in one simulator takes the whole batch (and the
evaluation) down, and every env must reset together. Here each worker is a ``spawn`` process owning its envs
(built from a picklable ``env_factory(task=..., seed=...)``, cached per (task, seed), so LIBERO's 6-10 s
construction is paid once per worker and task, and the next init state is a reset); it steps on command and
returns the policy's inputs. A worker that dies (segfault, ``os._exit``, OOM kill) or stops answering
(``step_timeout``) ends its episode as a recorded fault; it is replaced by a fresh process and the evaluation
goes on. A step that raises or goes unstable inside a worker is caught there by
:class:`~jopat_rl.envs.fault_guard.FaultGuard` and recorded the same way.

The policy lives in the main process, on its own device. The main loop serves replies as they arrive
(``multiprocessing.connection.wait``) and sends the slots that are ready together their next command after
ONE policy call for all of them, so no env waits for another (a LIBERO reset takes seconds; a lockstep
batch would stall every worker on it):

* a chunk policy (``make_jopat_policy``'s receding-horizon wrapper, or a bare ``JOPATActor``) keeps one
  action queue per env slot. Only the ready slots whose queue is empty are replanned, in one batched
  model call; the others pop their next queued action. So each env replans every ``replan_interval``
  (``cfg.executed_prefix``, 8) of its own steps, whatever the other envs do: never in lockstep.
* any other TensorDict policy (the scripted experts; a mapping ``task -> policy``) is called on the ready
  slots of each task at once.

The sampling noise of a JOPAT actor comes from one generator per episode, seeded by the episode's identity
(:meth:`EpisodeSpec.noise_seed`) and passed to the actor as the ``"sampling_noise"`` entry, and each
episode's env is re-seeded from its identity (:meth:`EpisodeSpec.env_seed`) before its reset. An episode's
result is therefore a function of its spec alone: independent of batching, worker count and order
(``tests/test_evaluation_parallel.py`` checks 2 batched workers against 1 serial worker).

Nothing is lost: every finished episode is appended to ``results_path`` (:class:`EpisodeLog`, one fsynced
JSON line, tagged with ``run_id``); a rerun with the same ``run_id`` skips the finished episodes, so a killed
evaluation resumes where it stopped and counts each episode once. One tqdm bar covers all episodes, with
the running success rate, the fault count and the ETA.

Example (state-only Meta-World with the scripted expert, 2 workers; about 10 s):
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
    'egl'
    >>> from functools import partial
    >>> from jopat_rl.envs.metaworld import make_metaworld_env
    >>> from jopat_rl.experts import make_metaworld_expert
    >>> specs = episode_specs(["reach-v3"], seeds=[0], episodes=4, max_steps=150)
    >>> report = evaluate_parallel({"reach-v3": make_metaworld_expert("reach-v3")}, specs,
    ...                            partial(make_metaworld_env, pixels=False), num_workers=2)  # doctest: +SKIP
    >>> report["reach-v3"].episodes  # doctest: +SKIP
    4
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import multiprocessing.connection
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from jopat_rl.envs.fault_guard import FAULT_CODE, FAULT_REASONS, FaultGuard
from jopat_rl.evaluation.episode_log import EpisodeLog
from jopat_rl.evaluation.results import EvalReport, TaskResult
from jopat_rl.keys import ACTION, SUCCESS

__all__ = ["EpisodeSpec", "episode_specs", "libero_episode_specs", "evaluate_parallel", "seed_episode",
           "libero_init_state", "report_from_records"]


def _hash_int(*parts) -> int:
    return int.from_bytes(hashlib.sha256("|".join(map(str, parts)).encode()).digest()[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run: ``task`` (``None`` for a single-task factory), the factory ``seed``, the ``episode``
    index within (task, seed) (LIBERO: the fixed init state id) and the evaluator's step limit."""

    task: str | None
    seed: int
    episode: int
    max_steps: int

    @property
    def key(self) -> str:
        """The episode's identity in the results log."""
        return f"{self.task}|{self.seed}|{self.episode}"

    @property
    def env_seed(self) -> int:
        """The env's seed for this episode (:func:`seed_episode`), from the episode's identity."""
        return _hash_int("env", self.task, self.seed, self.episode)

    @property
    def noise_seed(self) -> int:
        """The seed of this episode's policy-noise generator."""
        return _hash_int("policy", self.task, self.seed, self.episode)


def episode_specs(tasks: Sequence[str | None], seeds: Sequence[int], episodes: int, max_steps: int) -> list[EpisodeSpec]:
    """``episodes`` episodes per (task, seed), in task-major order."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    return [EpisodeSpec(t, int(s), i, int(max_steps)) for t in tasks for s in seeds for i in range(episodes)]


def libero_episode_specs(tasks: Sequence[str], init_states: int = 50, seed: int = 0,
                         max_steps: Mapping[str, int] | int | None = None) -> list[EpisodeSpec]:
    """The LIBERO protocol's episodes: for every ``"<suite>:<task_id>"`` task, one episode per fixed init state
    ``0 .. init_states-1``, at the suite's step limit (``LIBERO_MAX_STEPS``; an int overrides it), one fixed
    ``seed``."""
    from jopat_rl.envs.libero import LIBERO_MAX_STEPS

    specs = []
    for task in tasks:
        suite = task.rsplit(":", 1)[0]
        if isinstance(max_steps, int):
            limit = max_steps
        else:
            limits = dict(LIBERO_MAX_STEPS, **(max_steps or {}))
            if suite not in limits:
                raise KeyError(f"task {task!r}: no step limit for suite {suite!r}; known {sorted(limits)}")
            limit = limits[suite]
        specs += [EpisodeSpec(task, int(seed), i, int(limit)) for i in range(init_states)]
    return specs


# -- per-episode env set-up (run inside the worker; module-level so they pickle) ---------------------------
def seed_episode(env, spec: EpisodeSpec) -> None:
    """Default episode set-up: ``env.set_seed(spec.env_seed)`` (Meta-World: the layout drawn at the reset)."""
    env.set_seed(spec.env_seed)


def libero_init_state(env, spec: EpisodeSpec) -> None:
    """LIBERO episode set-up: the next reset starts from fixed init state ``spec.episode`` (torchrl
    ``LiberoEnv`` ``init_state_mode="fixed"``), the env seeded from the episode's identity."""
    base = getattr(env, "base_env", env)
    if not hasattr(base, "init_states") or base.init_states is None:
        raise TypeError(f"libero_init_state: expected a LIBERO env with init_states, got {type(base).__name__}")
    if not 0 <= spec.episode < len(base.init_states):
        raise ValueError(f"episode {spec.episode}: the task has {len(base.init_states)} init states")
    base.init_state_mode = "fixed"
    base.init_state_id = int(spec.episode)
    env.set_seed(spec.env_seed)


# -- the worker process ------------------------------------------------------------------------------------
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


class _Worker:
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


# -- the policy side ---------------------------------------------------------------------------------------
@dataclass
class _Slot:
    worker: _Worker
    spec: EpisodeSpec | None = None
    obs: dict | None = None
    queue: deque = field(default_factory=deque)
    steps: int = 0
    success: bool = False
    reward: float = 0.0
    generator: torch.Generator | None = None
    started: float = 0.0
    last_task: str | None = None


class _Queue:
    """The episodes still to run, per task, handed out with task locality: a worker stays on the task whose
    env it has built while that task has episodes left, else takes the task with the most episodes left per
    worker already on it. Building a LIBERO env costs 6-10 s; 40 tasks x 15 workers taking episodes in plain
    order would build every task in every worker. (Order changes no result: an episode depends on its spec.)"""

    def __init__(self, specs):
        self.tasks: dict = {}
        for s in specs:
            self.tasks.setdefault(s.task, deque()).append(s)

    def __len__(self) -> int:
        return sum(len(q) for q in self.tasks.values())

    def pop(self, last_task, busy_tasks: Sequence) -> EpisodeSpec:
        if self.tasks.get(last_task):
            task = last_task
        else:
            task = max((t for t, q in self.tasks.items() if q),
                       key=lambda t: len(self.tasks[t]) / (1 + list(busy_tasks).count(t)))
        spec = self.tasks[task].popleft()
        if not self.tasks[task]:
            del self.tasks[task]
        return spec


class _PolicyRunner:
    """Turns the observations of the slots that step now into one action each (see the module docstring)."""

    def __init__(self, policy, batched: bool):
        self.batched = batched
        self.policies = dict(policy) if isinstance(policy, Mapping) else None
        single = None if self.policies is not None else policy
        if isinstance(single, str):
            raise ValueError(f"policy {single!r}: the parallel evaluator takes a TensorDict policy (the random "
                             f"baseline runs through jopat_rl.evaluation.evaluate)")
        self.actor, self.chunk_key, self.interval = None, None, None
        if isinstance(single, MultiStepActorWrapper):
            self.actor, self.chunk_key = single.actor, single.chunk_keys[0]
            self.interval = int(single.replan_interval or single.n_steps)
        elif single is not None and hasattr(single, "action_chunk_key") and hasattr(single, "world_model"):
            self.actor, self.chunk_key = single, single.action_chunk_key
            self.interval = int(single.world_model.cfg.executed_prefix)
        self.single = single
        mods = [self.actor] if self.actor is not None else list((self.policies or {None: single}).values())
        keys = []
        for m in mods:
            for k in getattr(m, "in_keys", []):
                if k not in keys and k != getattr(single, "init_key", None):
                    keys.append(k)
        self.in_keys = keys
        wm = getattr(self.actor, "world_model", None)
        # per-episode noise needs an actor that reads its noise from the input (JOPATActor's noise_key)
        self.world_model = wm if wm is not None and getattr(self.actor, "noise_key", None) is not None else None

    @property
    def device(self) -> torch.device:
        if self.world_model is not None:
            from jopat_rl.devices import module_device

            return module_device(self.world_model)
        return torch.device("cpu")

    def start_episode(self, slot: _Slot) -> None:
        slot.queue.clear()
        if self.world_model is not None:
            from jopat_rl.devices import make_generator

            slot.generator = make_generator(self.device, slot.spec.noise_seed)

    def _batch(self, slots) -> TensorDict:
        data = {k: torch.from_numpy(np.stack([s.obs[k] for s in slots])) for k in self.in_keys if k in slots[0].obs}
        return TensorDict(data, batch_size=[len(slots)])

    def _call(self, module, slots, key) -> torch.Tensor:
        groups = [slots] if self.batched else [[s] for s in slots]
        outs = []
        for group in groups:
            td = self._batch(group)
            if self.world_model is not None:
                shapes = self.world_model.sample_shapes(1)
                td.set(self.actor.noise_key, TensorDict(
                    {m: torch.cat([torch.randn(shape, generator=s.generator, device=self.device) for s in group])
                     for m, shape in shapes.items()}, batch_size=[len(group)]))
            with torch.no_grad():
                outs.append(module(td).get(key).detach().cpu())
        return torch.cat(outs)

    def actions(self, slots: list[_Slot]) -> list[np.ndarray]:
        if not slots:
            return []
        if self.actor is not None:
            replan = [s for s in slots if not s.queue]
            if replan:
                chunks = self._call(self.actor, replan, self.chunk_key)
                for s, chunk in zip(replan, chunks):
                    s.queue.extend(chunk[: self.interval].numpy())
            return [s.queue.popleft() for s in slots]
        out: dict[int, np.ndarray] = {}
        by_task: dict = {}
        for i, s in enumerate(slots):
            by_task.setdefault(s.spec.task, []).append(i)
        for task, rows in by_task.items():
            if self.policies is not None:
                if task not in self.policies:
                    raise KeyError(f"no policy for task {task!r}; the policy mapping has {list(self.policies)}")
                module = self.policies[task]
            else:
                module = self.single
            acts = self._call(module, [slots[i] for i in rows], getattr(module, "out_keys", [ACTION])[0])
            for i, a in zip(rows, acts):
                out[i] = a.numpy()
        return [out[i] for i in range(len(slots))]


# -- the evaluation ----------------------------------------------------------------------------------------
def evaluate_parallel(
    policy,
    specs: Sequence[EpisodeSpec],
    env_factory: Callable,
    *,
    num_workers: int = 1,
    batched: bool = True,
    begin_episode: Callable = seed_episode,
    results_path: str | Path | None = None,
    run_id: str = "default",
    fault_tolerant: bool = True,
    step_timeout: float | None = 300.0,
    max_cached_envs: int = 2,
    progress: bool = True,
    start_method: str = "forkserver",
    preload: Sequence[str] = (),
) -> EvalReport:
    """Run every episode of ``specs`` on ``num_workers`` env processes; see the module docstring.

    Args:
        policy: a TensorDict policy (``make_jopat_policy(...)``, a ``JOPATActor``, a scripted expert) or a
            mapping ``task -> policy``; it runs in this process, on its own device.
        specs: the episodes (:func:`episode_specs`, :func:`libero_episode_specs`); keys must be unique.
        env_factory: picklable ``env_factory(task=..., seed=...)`` (``task`` left out for ``task=None`` specs)
            returning an unbatched ``EnvBase`` with ``("next", "success")`` and the policy's input keys; it is
            called in the worker processes.
        num_workers: env processes (each owns one env at a time, on one core).
        batched: one policy call for all the slots that need an action this step (``False``: one call per
            slot, the unbatched baseline of ``benchmarks/bench_eval_scaling.py``).
        begin_episode: ``begin_episode(env, spec)`` in the worker before each reset (:func:`seed_episode`,
            :func:`libero_init_state`); picklable.
        results_path: the per-episode JSONL (:class:`EpisodeLog`); episodes already there under ``run_id``
            are skipped (resume) and count in the report.
        run_id: the identity of this evaluation (checkpoint and settings); records of another ``run_id`` in
            the same file are never reused.
        fault_tolerant: wrap each env in :class:`FaultGuard` inside its worker.
        step_timeout: seconds a worker may take for one reset or step before it counts as hung (a fault).
        max_cached_envs: envs a worker keeps built, per (task, seed).
        progress: one tqdm bar over all episodes with the running success rate and ETA.
        start_method: the ``multiprocessing`` start method of the workers. ``"forkserver"`` (default): each
            worker forks from a clean single-threaded server process that has imported this module (and
            ``preload``) once, so a (re)started worker is ready in well under a second instead of the 5-10 s
            of a ``"spawn"`` interpreter, without ``"fork"``'s hazards (a parent's CUDA context, GL contexts
            or OpenMP threads copied into the child).
        preload: more modules for the fork server to import once (e.g. ``"jopat_rl.envs.metaworld"``); only
            the first evaluation of a process starts the server, so only its list counts.

    Returns:
        :class:`EvalReport` over all of ``specs`` (faults count as failed episodes and are listed in
        ``TaskResult.faults``; ``report.table()`` shows them in their own column).
    """
    specs = list(specs)
    keys = [s.key for s in specs]
    wanted = set(keys)
    if len(wanted) != len(keys):
        raise ValueError("specs: episode keys (task|seed|episode) must be unique")
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    log = EpisodeLog(results_path, run=run_id) if results_path is not None else None
    done = {k: r for k, r in (log.finished() if log else {}).items() if k in wanted}
    todo = _Queue(s for s in specs if s.key not in done)
    runner = _PolicyRunner(policy, batched)
    records = dict(done)
    bar = _progress_bar(len(specs), len(done), progress)
    _update_bar(bar, records, 0)
    if todo:
        ctx = mp.get_context(start_method)
        if start_method == "forkserver":
            ctx.set_forkserver_preload(["jopat_rl.evaluation.parallel", *preload])
        args = (env_factory, begin_episode, runner.in_keys, fault_tolerant, max_cached_envs)
        slots = [_Slot(_Worker(ctx, args, i)) for i in range(min(num_workers, len(todo)))]
        try:
            _run(slots, todo, runner, step_timeout, records, log, bar)
        finally:
            for s in slots:
                s.worker.close()
    if bar is not None:
        bar.close()
    return report_from_records(specs, records)


def _run(slots, todo, runner, step_timeout, records, log, bar) -> None:
    """The event loop: send each ready slot its next command (one batched policy call for all the slots
    that are ready together), then serve whichever replies arrive first. No slot waits for another: a LIBERO
    reset (the init state plus 10 settle steps, seconds) in one worker does not stall the others' steps."""

    def finish(slot: _Slot, fault: str | None = None):
        rec = {"key": slot.spec.key, "task": slot.spec.task, "seed": slot.spec.seed, "episode": slot.spec.episode,
               "success": bool(slot.success) and fault is None, "length": slot.steps, "reward": slot.reward,
               "fault": fault, "seconds": round(time.perf_counter() - slot.started, 3), "worker": slot.worker.index,
               "finished_at": round(time.time(), 3)}
        records[rec["key"]] = rec
        if log is not None:
            log.append(rec)
        _update_bar(bar, records, 1)

    def assign(slot: _Slot) -> bool:
        last = slot.spec.task if slot.spec is not None else slot.last_task
        slot.spec = None
        if not todo:
            return False
        busy = [s.spec.task for s in slots if s.spec is not None]
        slot.spec, slot.steps, slot.success, slot.reward = todo.pop(last, busy), 0, False, 0.0
        slot.last_task = slot.spec.task
        slot.obs, slot.started = None, time.perf_counter()
        runner.start_episode(slot)
        return True

    inflight: dict = {}  # slot index -> (command, time sent)

    def dispatch(ready: list[_Slot]):
        stepping = [s for s in ready if s.obs is not None]
        actions = dict(zip(map(id, stepping), runner.actions(stepping)))
        for s in ready:
            msg = ("step", actions[id(s)]) if s.obs is not None else ("reset", s.spec)
            if s.worker.send(msg):
                inflight[s.worker.index] = (msg[0], time.monotonic())
            else:  # its worker is gone: the episode is a fault, a fresh worker takes the next one
                handle(s, msg[0], ("crash", "worker pipe closed"))
                if s.spec is not None:
                    dispatch([s])

    def handle(s: _Slot, cmd: str, reply) -> None:
        kind = reply[0]
        if kind == "build_error":
            raise RuntimeError(f"env_factory failed for task {s.spec.task!r}, seed {s.spec.seed} in a worker:\n"
                               f"{reply[1]}")
        if kind in ("crash", "fault"):
            finish(s, reply[1])
            if kind == "crash":
                s.worker.restart()
            assign(s)
            return
        _, obs, info = reply
        s.obs = obs
        if cmd == "step":
            s.steps += 1
            s.success |= info["success"]
            s.reward += info["reward"]
            if info.get("fault"):
                finish(s, info["fault"])
                assign(s)
            elif info["done"] or s.steps >= s.spec.max_steps:
                finish(s)
                assign(s)

    for s in slots:
        assign(s)
    dispatch([s for s in slots if s.spec is not None])
    by_index = {s.worker.index: s for s in slots}
    while inflight:
        conns = {by_index[i].worker.conn: by_index[i] for i in inflight}
        ready = mp.connection.wait(list(conns), timeout=0.5)
        served = []
        for conn in ready:
            s = conns[conn]
            cmd, _ = inflight.pop(s.worker.index)
            try:
                reply = conn.recv()
            except (EOFError, OSError):
                reply = s.worker.death()
            handle(s, cmd, reply)
            served.append(s)
        now = time.monotonic()
        for i, (cmd, sent) in list(inflight.items()):
            s = by_index[i]
            if s in served:
                continue
            if not s.worker.proc.is_alive() and not s.worker.conn.poll(0):
                inflight.pop(i)
                handle(s, cmd, s.worker.death())
                served.append(s)
            elif step_timeout is not None and now - sent > step_timeout:
                inflight.pop(i)
                handle(s, cmd, ("crash", f"worker did not answer a {cmd} within {step_timeout} s"))
                served.append(s)
        dispatch([s for s in served if s.spec is not None and s.worker.index not in inflight])


def report_from_records(specs: Sequence[EpisodeSpec], records: Mapping[str, dict]) -> EvalReport:
    """The :class:`EvalReport` of ``specs`` from their records (``key -> record``), per task in spec order."""
    missing = [s.key for s in specs if s.key not in records]
    if missing:
        raise KeyError(f"no record for episodes {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    by_task: dict = {}
    for s in specs:
        by_task.setdefault(s.task if s.task is not None else "env", []).append(records[s.key])
    results = {}
    for task, recs in by_task.items():
        results[task] = TaskResult.from_episodes(
            task, [r["success"] for r in recs], [r["length"] for r in recs],
            sum(float(r.get("seconds", 0.0)) for r in recs),
            [f"episode {r['episode']} (seed {r['seed']}): {r['fault']}" for r in recs if r.get("fault")])
    return EvalReport(results)


def _progress_bar(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="evaluate", unit="ep", dynamic_ncols=True)


def _update_bar(bar, records: Mapping[str, dict], n: int) -> None:
    if bar is None:
        return
    recs = list(records.values())
    wins = sum(bool(r["success"]) for r in recs)
    faults = sum(bool(r.get("fault")) for r in recs)
    bar.set_postfix(sr=f"{wins}/{len(recs)}" + (f" ({100 * wins / len(recs):.0f}%)" if recs else ""), faults=faults,
                    refresh=False)
    if n:
        bar.update(n)

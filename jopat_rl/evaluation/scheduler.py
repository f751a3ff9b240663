"""The event loop of :func:`~jopat_rl.evaluation.evaluate` over worker processes: who runs which episode, when.

The main loop serves replies as they arrive (``multiprocessing.connection.wait``) and sends the slots that
are ready together their next command after ONE policy call for all of them
(:class:`~jopat_rl.evaluation.policy_runner.PolicyRunner`), so no env waits for another (a LIBERO reset takes
seconds; a lockstep batch would stall every worker on it). A worker that dies or stops answering
(``step_timeout``) ends its episode as a recorded fault and is replaced; every finished episode is handed to
``on_finish`` (the results log and the progress bar).
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Sequence

from tensordict import TensorDictBase

from jopat_rl.evaluation.episodes import EpisodeSpec
from jopat_rl.evaluation.workers import Worker

__all__ = ["EpisodeQueue", "Slot", "run_episodes"]


@dataclass
class Slot:
    """One worker and the episode it runs now (``spec`` None: idle)."""

    worker: Worker
    spec: EpisodeSpec | None = None
    obs: dict | None = None
    carry: TensorDictBase | None = None  # the chunk executor's state for this episode
    steps: int = 0
    success: bool = False
    reward: float = 0.0
    started: float = 0.0
    last_task: str | None = None

    @property
    def index(self) -> int:
        return self.worker.index


class EpisodeQueue:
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


class _Loop:
    """The state of one run: the slots, the queue and the commands in flight (see :func:`run_episodes`)."""

    def __init__(self, slots, todo, runner, step_timeout, on_finish: Callable[[dict], None]):
        self.slots, self.todo, self.runner = slots, todo, runner
        self.step_timeout, self.on_finish = step_timeout, on_finish
        self.inflight: dict = {}  # slot index -> (command, time sent)
        self.by_index = {s.index: s for s in slots}

    def finish(self, slot: Slot, fault: str | None = None) -> None:
        spec = slot.spec
        self.on_finish({"key": spec.key, "task": spec.task, "seed": spec.seed, "episode": spec.episode,
                        "success": bool(slot.success) and fault is None, "length": slot.steps,
                        "reward": slot.reward, "fault": fault, "seconds": round(time.perf_counter() - slot.started, 3),
                        "worker": slot.index, "finished_at": round(time.time(), 3)})

    def assign(self, slot: Slot) -> bool:
        last = slot.spec.task if slot.spec is not None else slot.last_task
        slot.spec = None
        if not self.todo:
            return False
        busy = [s.spec.task for s in self.slots if s.spec is not None]
        slot.spec, slot.steps, slot.success, slot.reward = self.todo.pop(last, busy), 0, False, 0.0
        slot.last_task = slot.spec.task
        slot.obs, slot.started = None, time.perf_counter()
        self.runner.start_episode(slot)
        return True

    def dispatch(self, ready: list[Slot]) -> None:
        stepping = [s for s in ready if s.obs is not None]
        actions = dict(zip(map(id, stepping), self.runner.actions(stepping)))
        for s in ready:
            msg = ("step", actions[id(s)]) if s.obs is not None else ("reset", s.spec)
            if s.worker.send(msg):
                self.inflight[s.index] = (msg[0], time.monotonic())
            else:  # its worker is gone: the episode is a fault, a fresh worker takes the next one
                self.handle(s, msg[0], ("crash", "worker pipe closed"))
                if s.spec is not None:
                    self.dispatch([s])

    def handle(self, s: Slot, cmd: str, reply) -> None:
        kind = reply[0]
        if kind == "build_error":
            raise RuntimeError(f"env_factory failed for task {s.spec.task!r}, seed {s.spec.seed} in a worker:\n"
                               f"{reply[1]}")
        if kind in ("crash", "fault"):
            self.finish(s, reply[1])
            if kind == "crash":
                s.worker.restart()
            self.assign(s)
            return
        _, obs, info = reply
        s.obs = obs
        if cmd == "step":
            s.steps += 1
            s.success |= info["success"]
            s.reward += info["reward"]
            if info.get("fault"):
                self.finish(s, info["fault"])
                self.assign(s)
            elif info["done"] or s.steps >= s.spec.max_steps:
                self.finish(s)
                self.assign(s)

    def serve(self) -> list[Slot]:
        """Handle the replies that arrived, the dead workers and the hung ones; the slots served."""
        conns = {self.by_index[i].worker.conn: self.by_index[i] for i in self.inflight}
        served = []
        for conn in mp.connection.wait(list(conns), timeout=0.5):
            s = conns[conn]
            cmd, _ = self.inflight.pop(s.index)
            try:
                reply = conn.recv()
            except (EOFError, OSError):
                reply = s.worker.death()
            self.handle(s, cmd, reply)
            served.append(s)
        now = time.monotonic()
        for i, (cmd, sent) in list(self.inflight.items()):
            s = self.by_index[i]
            if s in served:
                continue
            if not s.worker.proc.is_alive() and not s.worker.conn.poll(0):
                self.inflight.pop(i)
                self.handle(s, cmd, s.worker.death())
                served.append(s)
            elif self.step_timeout is not None and now - sent > self.step_timeout:
                self.inflight.pop(i)
                self.handle(s, cmd, ("crash", f"worker did not answer a {cmd} within {self.step_timeout} s"))
                served.append(s)
        return served


def run_episodes(slots: list[Slot], todo: EpisodeQueue, runner, step_timeout: float | None,
                 on_finish: Callable[[dict], None]) -> None:
    """Run every episode of ``todo`` on ``slots``: send each ready slot its next command (one batched policy
    call for all the slots that are ready together), then serve whichever replies arrive first. No slot waits
    for another: a LIBERO reset (the init state plus 10 settle steps, seconds) in one worker does not stall
    the others' steps."""
    loop = _Loop(slots, todo, runner, step_timeout, on_finish)
    for s in slots:
        loop.assign(s)
    loop.dispatch([s for s in slots if s.spec is not None])
    while loop.inflight:
        served = loop.serve()
        loop.dispatch([s for s in served if s.spec is not None and s.index not in loop.inflight])

"""The collector protocol of :func:`~jopat_rl.evaluation.evaluate` (called without ``specs``): complete
episodes through a TorchRL collector, per task and seed, in this process.

:func:`collect_report` runs a policy on one or more tasks through a TorchRL
:class:`~torchrl.collectors.Collector` that yields complete trajectories (``trajs_per_batch``), optionally
over ``num_envs`` parallel envs, for every seed in ``seeds``, and returns an :class:`EvalReport`.

Its episodes are consecutive episodes of one env per seed, with the policy's own noise stream over all of
them (``ParallelEnv``/``SerialEnv`` workers step in lockstep and one crash ends the batch): the in-training
evaluations, the random baseline and videos. Benchmark-scale runs (LIBERO's 2,000 episodes) give
:func:`~jopat_rl.evaluation.evaluate` a list of specs instead: restartable worker processes, a batched
policy, a resumable per-episode log, one independently seeded episode per spec. The two share the fault
wrapper and the report types.

Example (state-only Meta-World with the scripted expert, about 2 s):
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
    'egl'
    >>> from jopat_rl.envs.metaworld import make_metaworld_env
    >>> from jopat_rl.evaluation import evaluate
    >>> from jopat_rl.experts import make_metaworld_expert
    >>> def state_only(task, seed):
    ...     return make_metaworld_env(task, seed, pixels=False)
    >>> report = evaluate({"reach-v3": make_metaworld_expert("reach-v3")}, state_only, episodes=3, seeds=[0])
    >>> report["reach-v3"].successes
    3
    >>> print(report.table())  # doctest: +SKIP
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import RandomPolicy

from jopat_rl.envs.fault_guard import FAULT_CODE, FAULT_REASONS, FaultGuard
from jopat_rl.evaluation.results import EvalReport, TaskResult
from jopat_rl.keys import PIXELS, SUCCESS, TASK_INDEX
from jopat_rl.loggers import MP4Logger

__all__ = ["collect_report", "episode_stats"]


def episode_stats(batch: TensorDictBase, success_key=("next", SUCCESS)) -> tuple[list[bool], list[int]]:
    """Success flag and length of every trajectory in a flat (``traj_format="cat"``) batch."""
    ids = batch.get(("collector", "traj_ids")).reshape(-1)
    success = batch.get(success_key).reshape(ids.shape[0], -1).any(-1)
    flags, lengths = [], []
    for traj in torch.unique_consecutive(ids):
        mask = ids == traj
        flags.append(bool(success[mask].any()))
        lengths.append(int(mask.sum()))
    return flags, lengths


def _build_env(env_factory: Callable[..., EnvBase], task, seed: int, num_envs: int, parallel: bool,
               fault_tolerant: bool = False) -> tuple[EnvBase, list]:
    guards: list[FaultGuard] = []

    def make(i: int):
        kwargs = {"seed": seed + i}
        if task is not None:
            kwargs["task"] = task

        def build():
            env = env_factory(**kwargs)
            if fault_tolerant:
                env = FaultGuard(env)
                guards.append(env)  # only reachable in this process (num_envs == 1 or SerialEnv)
            return env

        return build

    if num_envs == 1:
        return make(0)(), guards
    cls = ParallelEnv if parallel else SerialEnv
    return cls(num_envs, [make(i) for i in range(num_envs)]), guards


def collect_report(
    policy,
    env_factory: Callable[..., EnvBase],
    episodes: int = 50,
    seeds: Sequence[int] = (0,),
    tasks: Sequence[str] | None = None,
    *,
    num_envs: int = 1,
    parallel: bool = True,
    video_dir: str | Path | None = None,
    video_key=PIXELS,
    success_key=("next", SUCCESS),
    frames_per_batch: int = 200,
    progress: bool = False,
    fault_tolerant: bool = True,
) -> EvalReport:
    """Evaluate ``policy`` for ``episodes`` episodes per seed on every task.

    Args:
        policy: a TensorDict policy (e.g. a ``TensorDictModule``), a mapping
            ``task -> policy`` (scripted experts are per task), or ``"random"`` for
            torchrl's ``RandomPolicy`` over each env's (batched) action spec.
        env_factory: called as ``env_factory(task=task, seed=seed)`` (``task`` is omitted
            when ``tasks`` is None and ``policy`` is not a mapping); must return an
            ``EnvBase`` whose steps carry ``("next", "success")``. The task reaches a
            task-conditioned policy through the env: the env built for ``task`` emits its
            ``"task_index"`` (``make_policy_transforms(cfg, task=task)``, LIBERO's
            ``make_libero_env(..., config=cfg)``), so one multi-task policy runs every task; an env
            that does not emit it for a policy that reads it is refused before any episode.
        episodes: complete episodes per (task, seed).
        seeds: one env (or ``num_envs`` envs seeded ``seed, seed+1, ...``) per seed.
        tasks: task names; defaults to the keys of ``policy`` if it is a mapping.
        num_envs: > 1 batches that many envs (``ParallelEnv`` if ``parallel`` else ``SerialEnv``).
        video_dir: if set, a torchrl ``VideoRecorder`` writes one mp4 per task and seed
            (the ``video_key`` frames of the whole run) under ``video_dir``.
        frames_per_batch: collector polling granularity.
        progress: print one line per finished (task, seed).
        fault_tolerant: wrap every env in :class:`FaultGuard`: a step that raises or goes
            numerically unstable ends that episode as a failure, recorded in
            ``TaskResult.faults``, and the evaluation continues.

    Returns:
        :class:`EvalReport`; ``report.table()`` gives the per-task table with 95% Wilson
        intervals, ``report.suite_table(suites)`` the Table-1 row.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    policies = _policies_per_task(policy, tasks)
    results: dict[str, TaskResult] = {}
    for task in policies:
        flags: list[bool] = []
        lengths: list[int] = []
        faults: list[str] = []
        t0 = time.perf_counter()
        for seed in seeds:
            env, guards = _build_env(env_factory, task, int(seed), num_envs, parallel, fault_tolerant)
            recorder = None
            if video_dir is not None:
                env, recorder = _attach_recorder(env, video_dir, f"{task or 'env'}_seed{seed}", video_key)
            batch = _collect(env, _resolve_policy(policies[task], env), task, episodes, frames_per_batch, recorder)
            if success_key not in batch.keys(True):
                raise KeyError(f"the env must output {success_key!r}; the batch has {list(batch.keys(True, True))}")
            f, lens = episode_stats(batch, success_key)
            if ("next", FAULT_CODE) in batch.keys(True):
                faults += _fault_reasons(batch, guards, len(flags), seed, episodes)
            flags += f[:episodes]
            lengths += lens[:episodes]
            if progress:
                print(f"[evaluate] {task} seed={seed}: {sum(f[:episodes])}/{episodes} successes"
                      + (f", {len(faults)} faults so far" if faults else ""))
        name = task if task is not None else "env"
        results[name] = TaskResult.from_episodes(name, flags, lengths, time.perf_counter() - t0, faults)
    return EvalReport(results)


def _policies_per_task(policy, tasks) -> dict:
    """``task -> policy`` over ``tasks`` (default: the mapping's keys, or the one task ``None``)."""
    if isinstance(policy, Mapping):
        policies = dict(policy)
        tasks = list(tasks) if tasks is not None else list(policies)
        missing = [t for t in tasks if t not in policies]
        if missing:
            raise KeyError(f"no policy for tasks {missing}; policy mapping has {list(policies)}")
        return {t: policies[t] for t in tasks}
    return {t: policy for t in (list(tasks) if tasks is not None else [None])}


def _resolve_policy(policy, env: EnvBase):
    """``"random"``: torchrl's ``RandomPolicy`` over the env's (batched) action spec; a module: itself."""
    if isinstance(policy, str):
        if policy != "random":
            env.close()
            raise ValueError(f"policy strings: only 'random' is known, got {policy!r}")
        return RandomPolicy(env.full_action_spec)
    return policy


def _collect(env: EnvBase, policy, task, episodes: int, frames_per_batch: int, recorder) -> TensorDictBase:
    """The first batch of ``episodes`` complete trajectories of ``policy`` on ``env``; the env is closed after."""
    _check_task_key(env, policy, task)
    # The env is the one the policy was built for (the JOPAT policy's InitTracker / CatFrames come with it,
    # make_jopat_policy checks them); torchrl's default would warn that any module policy (a scripted
    # expert too) "needs" an InitTracker, and from v0.15 append one, changing the env under the policy.
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1,
                          trajs_per_batch=episodes, traj_format="cat", auto_register_policy_transforms=False)
    try:
        return next(iter(collector))
    finally:
        collector.shutdown()
        if recorder is not None:
            recorder.dump()
        if not env.is_closed:
            env.close()


def _check_task_key(env: EnvBase, policy, task) -> None:
    """A task-conditioned policy reads ``task_index``, which only the env can give (each env knows its own
    task; ``jopat_rl.transforms.task_transforms``). Refuse an env without it before any episode runs, rather
    than failing on the first step inside the collector."""
    if TASK_INDEX in list(getattr(policy, "in_keys", [])) and TASK_INDEX not in env.observation_spec.keys(True):
        env.close()
        raise KeyError(f"key {TASK_INDEX!r}: the policy is task-conditioned, but the env for task {task!r} does "
                       f"not emit it; build the env with jopat_rl.transforms.make_policy_transforms(cfg, task=...) "
                       f"(LIBERO: make_libero_env(..., config=cfg))")


def _fault_reasons(batch: TensorDictBase, guards: list, offset: int, seed: int, episodes: int) -> list[str]:
    """``"episode i (seed s): reason"`` for every trajectory of ``batch`` that ended in a fault."""
    ids = batch.get(("collector", "traj_ids")).reshape(-1)
    codes = batch.get(("next", FAULT_CODE)).reshape(ids.shape[0], -1).amax(-1)
    records = [r for g in guards for r in g.faults] if len(guards) == 1 else []
    out = []
    for i, traj in enumerate(torch.unique_consecutive(ids)[:episodes].tolist()):
        code = int(codes[ids == traj].max())
        if code:
            reason = records.pop(0)["reason"] if records else FAULT_REASONS.get(code, f"fault code {code}")
            out.append(f"episode {offset + i} (seed {seed}): {reason}")
    return out


def _attach_recorder(env: EnvBase, video_dir, tag: str, video_key):
    from torchrl.record import VideoRecorder

    recorder = VideoRecorder(logger=MP4Logger(tag, video_dir), tag=tag, in_keys=[video_key], skip=1,
                             make_grid=False)
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    env.append_transform(recorder)
    return env, recorder

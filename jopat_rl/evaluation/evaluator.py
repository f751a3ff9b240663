"""The evaluator: :func:`evaluate`, the one entry point of every evaluation, and its report.

Given a list of :class:`~jopat_rl.evaluation.episodes.EpisodeSpec` (task, seed, episode index, step limit),
:func:`evaluate` runs each episode on ``num_workers`` simulator processes (``num_workers=1`` is the serial
run) with the policy in this process, on its own device, and returns an
:class:`~jopat_rl.evaluation.results.EvalReport` with 95% Wilson intervals:

* the workers (:mod:`.workers`) own the envs; a crashed or hung simulator ends its episode as a recorded
  fault, is replaced, and the evaluation goes on; a step that raises or goes unstable is caught in the worker
  by :class:`~jopat_rl.envs.fault_guard.FaultGuard` and recorded the same way;
* the policy (:mod:`.policy_runner`) answers the workers that are ready together in one batched call; a
  JOPAT policy replans each env every ``replan_interval`` of its own steps through torchrl's
  ``MultiStepActorWrapper``, with one noise generator per episode;
* each episode's env is re-seeded from its identity before its reset (``begin_episode``) and its policy
  noise is seeded from it, so an episode's result is a function of its spec alone: independent of batching,
  worker count and order (``tests/test_evaluation_parallel.py`` checks 2 batched workers against 1 serial
  worker);
* every finished episode is appended to ``results_path`` (:class:`~jopat_rl.evaluation.episode_log.EpisodeLog`,
  one fsynced JSON line, tagged with ``run_id``); a rerun with the same ``run_id`` skips the finished
  episodes, so a killed evaluation resumes where it stopped and counts each episode once. One tqdm bar
  covers all episodes, with the running success rate, the fault count and the ETA.

Without ``specs``, :func:`evaluate` runs consecutive episodes of one env per (task, seed) in this process,
through a TorchRL collector (:func:`~jopat_rl.evaluation.collector.collect_report`): the in-training
evaluations, the random baseline (whose actions come from the global generator, not per episode) and videos.
Its episodes are another protocol (one env and one noise stream over all the episodes of a seed), kept as it
is so that the numbers of every recipe stay what they were.

Example (state-only Meta-World with the scripted expert, 2 workers; about 10 s):
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
    'egl'
    >>> from functools import partial
    >>> from jopat_rl.envs.metaworld import make_metaworld_env
    >>> from jopat_rl.evaluation.episodes import episode_specs
    >>> from jopat_rl.experts import make_metaworld_expert
    >>> specs = episode_specs(["reach-v3"], seeds=[0], episodes=4, max_steps=150)
    >>> report = evaluate({"reach-v3": make_metaworld_expert("reach-v3")}, partial(make_metaworld_env, pixels=False),
    ...                   specs, num_workers=2)  # doctest: +SKIP
    >>> report["reach-v3"].episodes  # doctest: +SKIP
    4
"""

from __future__ import annotations

import inspect
import multiprocessing as mp
from pathlib import Path
from typing import Callable, Mapping, Sequence

from jopat_rl.evaluation.collector import collect_report
from jopat_rl.evaluation.episode_log import EpisodeLog
from jopat_rl.evaluation.episodes import EpisodeSpec, seed_episode
from jopat_rl.evaluation.policy_runner import PolicyRunner
from jopat_rl.evaluation.results import EvalReport, TaskResult
from jopat_rl.evaluation.scheduler import EpisodeQueue, Slot, run_episodes
from jopat_rl.evaluation.workers import Worker
from jopat_rl.modules.policy import make_jopat_policy
from jopat_rl.modules.world_model import JOPATWorldModel

__all__ = ["evaluate", "report_from_records"]


def evaluate(policy, env_factory: Callable, specs: Sequence[EpisodeSpec] | None = None, *, num_workers: int = 1,
             **options) -> EvalReport:
    """Evaluate ``policy`` on the episodes ``specs`` over ``num_workers`` simulator processes (module doc).

    Args:
        policy: a TensorDict policy (``make_jopat_policy(...)``, a ``JOPATActor``, a scripted expert), a
            mapping ``task -> policy``, or a ``JOPATWorldModel`` (run as ``make_jopat_policy(model)``); it runs in
            this process, on its own device.
        env_factory: picklable ``env_factory(task=..., seed=...)`` (``task`` left out for ``task=None`` specs)
            returning an unbatched ``EnvBase`` with ``("next", "success")`` and the policy's input keys; it is
            called in the worker processes.
        specs: the episodes (:func:`~jopat_rl.evaluation.episodes.episode_specs`,
            :func:`~jopat_rl.evaluation.episodes.libero_episode_specs`);
            keys must be unique. ``None``: the in-process collector protocol, whose ``options`` are those of
            :func:`~jopat_rl.evaluation.collector.collect_report` (``episodes``, ``seeds``, ``tasks``,
            ``num_envs``, ``video_dir`` ...; ``policy`` may also be ``"random"``).
        num_workers: env processes (each owns one env at a time, on one core).
        **options: of the worker run: ``batched`` (default True: one policy call for all the slots that need an
            action this step; ``False``: one call per slot, the unbatched baseline of
            ``benchmarks/bench_eval_scaling.py``), ``begin_episode`` (``begin_episode(env, spec)`` in the worker
            before each reset, picklable: :func:`~jopat_rl.evaluation.episodes.seed_episode` (default),
            :func:`~jopat_rl.evaluation.episodes.libero_init_state`), ``results_path`` (the per-episode JSONL;
            episodes already there under ``run_id`` are skipped and count in the report), ``run_id`` (the
            identity of this evaluation: checkpoint and settings), ``fault_tolerant`` (default True: wrap each
            env in ``FaultGuard`` inside its worker), ``step_timeout`` (default 300 s for one reset or step
            before the worker counts as hung), ``max_cached_envs`` (default 2, per worker), ``progress``
            (default True: the tqdm bar), ``start_method`` and ``preload`` (:func:`_start_workers`).

    Returns:
        :class:`EvalReport` over all of ``specs`` (faults count as failed episodes and are listed in
        ``TaskResult.faults``; ``report.table()`` shows them in their own column).
    """
    if isinstance(policy, JOPATWorldModel):
        policy = make_jopat_policy(policy)
    run = collect_report if specs is None else _evaluate_specs
    unknown = sorted(set(options) - set(inspect.signature(run).parameters))
    if unknown:
        raise TypeError(f"evaluate: options {unknown} do not apply "
                        + ("without specs (the in-process collector protocol)" if specs is None else
                           "to a run of specs on worker processes (episodes/seeds/tasks/num_envs/video_dir are "
                           "the collector protocol's: leave specs out)"))
    if specs is None:
        if num_workers != 1:
            raise ValueError(f"num_workers={num_workers}: the collector protocol (no specs) runs in this process; "
                             f"give specs (episode_specs(...)) to run on worker processes")
        return collect_report(policy, env_factory, **options)
    return _evaluate_specs(policy, env_factory, list(specs), num_workers=num_workers, **options)


def _evaluate_specs(policy, env_factory: Callable, specs: list[EpisodeSpec], *, num_workers: int = 1,
                    batched: bool = True, begin_episode: Callable = seed_episode,
                    results_path: str | Path | None = None, run_id: str = "default", fault_tolerant: bool = True,
                    step_timeout: float | None = 300.0, max_cached_envs: int = 2, progress: bool = True,
                    start_method: str = "forkserver", preload: Sequence[str] = ()) -> EvalReport:
    keys = [s.key for s in specs]
    wanted = set(keys)
    if len(wanted) != len(keys):
        raise ValueError("specs: episode keys (task|seed|episode) must be unique")
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    log = EpisodeLog(results_path, run=run_id) if results_path is not None else None
    done = {k: r for k, r in (log.finished() if log else {}).items() if k in wanted}
    todo = EpisodeQueue(s for s in specs if s.key not in done)
    runner = PolicyRunner(policy, batched)
    records = dict(done)
    bar = _progress_bar(len(specs), len(done), progress)
    _update_bar(bar, records, 0)

    def on_finish(rec: dict) -> None:
        records[rec["key"]] = rec
        if log is not None:
            log.append(rec)
        _update_bar(bar, records, 1)

    if todo:
        args = (env_factory, begin_episode, runner.in_keys, fault_tolerant, max_cached_envs)
        slots = _start_workers(args, min(num_workers, len(todo)), start_method, preload)
        try:
            run_episodes(slots, todo, runner, step_timeout, on_finish)
        finally:
            for s in slots:
                s.worker.close()
    if bar is not None:
        bar.close()
    return report_from_records(specs, records)


def _start_workers(args, n: int, start_method: str, preload: Sequence[str]) -> list[Slot]:
    """``n`` worker processes. ``start_method="forkserver"`` (default): each worker forks from a clean
    single-threaded server process that has imported the worker module (and ``preload``, e.g.
    ``"jopat_rl.envs.metaworld"``) once, so a (re)started worker is ready in well under a second instead of the
    5-10 s of a ``"spawn"`` interpreter, without ``"fork"``'s hazards (a parent's CUDA context, GL contexts or
    OpenMP threads copied into the child). Only the first evaluation of a process starts the server, so only
    its ``preload`` counts."""
    ctx = mp.get_context(start_method)
    if start_method == "forkserver":
        ctx.set_forkserver_preload(["jopat_rl.evaluation.workers", *preload])
    return [Slot(Worker(ctx, args, i)) for i in range(n)]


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

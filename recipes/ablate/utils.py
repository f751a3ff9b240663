"""Builders, the config check, the work claiming and the result files of the benchmark recipe.

Layout of ``run_dir``::

    <arm>/seed<s>/pretrain/, finetune/          training stages (checkpoints, loss history)
    <arm>/seed<s>/episodes/<task>.json          evaluated episodes, rewritten atomically per chunk
    <arm>/seed<s>/.claim                        the pid of the process working on it
    baselines/<policy>/<task>.json              scripted expert and random policy, same episodes
    table.md, metrics.json, benchmark.png       the report (rebuilt from the files above)
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

from omegaconf import OmegaConf

from jopat_rl.atomic import atomic_write_text, pid_alive
from jopat_rl.config import VARIANTS
from recipes.common import checks, stages
from recipes.common.recipe_config import Checker


def validate(cfg) -> None:
    c = Checker(cfg, "recipes/ablate/config.yaml")
    checks.check_common(c)
    checks.check_model(c)
    seeds = c.get("seeds")
    if seeds is not None and (not len(seeds) or not all(isinstance(s, int) and s >= 0 for s in seeds)):
        c.add(f"seeds: expected a non-empty list of integers >= 0, got {list(seeds)}")
    arms = c.get("arms")
    if arms is not None:
        if not len(arms):
            c.add("arms: expected at least one arm")
        for name, spec in arms.items():
            if not isinstance(spec, dict) and not OmegaConf.is_dict(spec):
                c.add(f"arms.{name}: expected {{variant: ..., pretrained: ...}}, got {spec!r}")
            elif spec.get("variant") not in VARIANTS:
                c.add(f"arms.{name}.variant: expected one of {list(VARIANTS)}, got {spec.get('variant')!r}")
            elif not isinstance(spec.get("pretrained", False), bool):
                c.add(f"arms.{name}.pretrained: expected true or false, got {spec.get('pretrained')!r}")
        ref = c.get("reference_arm", None)
        if ref is not None and ref not in arms:
            c.add(f"reference_arm: {ref!r} is not one of the arms {list(arms)}")
        unknown = [a for a in (c.get("select", None) or []) if a not in arms]
        if unknown:
            c.add(f"select: {unknown} are not arms; the arms are {list(arms)}")
    need_video = arms is not None and any(bool(s.get("pretrained", False)) for s in arms.values())
    checks.check_data(c, need_demos=True, need_video=need_video)
    checks.check_stage(c, "pretrain")
    checks.check_stage(c, "finetune")
    c.integer("eval.episodes", 1, 50)  # MT1 has 50 layouts per seed
    c.integer("eval.layout_seed", 0)
    c.integer("eval.num_envs", 1)
    c.integer("eval.max_steps", 1)
    if c.get("eval.layout_seed", None) is not None and c.get("eval.layout_seed") == c.get("data.seed", None):
        c.add(f"eval.layout_seed: {c.get('eval.layout_seed')} is the demo seed data.seed; evaluation layouts "
              f"must be held out")
    c.integer("bootstrap.resamples", 100)
    c.raise_if_any()


def tasks(cfg) -> list[str]:
    t = cfg.data.get("task") or []
    return [t] if isinstance(t, str) else list(t)


def prepare(cfg):
    """The config with ``model.task_names`` filled in (demo tasks, then video tasks) when empty."""
    cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    if cfg.model.get("task_conditioning", "none") != "none" and not cfg.model.get("task_names"):
        video = list(cfg.data.get("video_tasks") or [])
        cfg.model.task_names = tasks(cfg) + [t for t in video if t not in tasks(cfg)]
    return cfg


def selected_arms(cfg) -> list[str]:
    """The arms this process runs: ``select`` (all when empty). The report covers every arm on disk."""
    return list(cfg.get("select") or []) or list(cfg.arms)


def needs_video(cfg) -> bool:
    return any(bool(cfg.arms[a].get("pretrained", False)) for a in selected_arms(cfg))


def make_data(cfg):
    bs = max(cfg.pretrain.batch_size, cfg.finetune.batch_size)
    return stages.make_data(cfg, demos=True, videos=needs_video(cfg), batch_size=bs, progress=cfg.progress)



def seed_config(cfg, seed: int):
    """The config one training seed runs with (``seed`` drives initialisation, batches and sampling)."""
    return OmegaConf.merge(cfg, {"seed": int(seed)})


def job_dir(run_dir: Path, arm: str, seed: int) -> Path:
    return Path(run_dir) / arm / f"seed{seed}"


def episode_layouts(cfg) -> list[int]:
    """Episode ``i`` of every task plays layout ``i`` of ``MT1(task, seed=eval.layout_seed)``."""
    return list(range(int(cfg.eval.episodes)))


# --- claiming work -------------------------------------------------------------------------------
@contextlib.contextmanager
def claim(folder: Path):
    """Yield True if this process now owns ``folder`` (a lock file with its pid), False if a live
    process does. A lock whose process is gone (killed) is taken over. Released on exit."""
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / ".claim"
    mine = False
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and (pid == os.getpid() or pid_alive(pid)):
                break
            lock.unlink(missing_ok=True)  # stale: its process was killed
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        mine = True
        break
    try:
        yield mine
    finally:
        if mine:
            lock.unlink(missing_ok=True)


@contextlib.contextmanager
def wall_time_record(folder: Path, provenance: dict):
    """Append this process's time on the job to ``folder/wall_time.json`` (one entry per run or resume, with
    its commit, machine and command, and whether it finished), so a job's wall time survives interruptions.
    A job already recorded as finished is not recorded again (a rerun only passes over it). A SIGKILLed run
    writes no entry: its time is missing from the sum."""
    from recipes.common.report import write_json

    path = Path(folder) / "wall_time.json"
    if path.exists() and json.loads(path.read_text())["runs"][-1]["finished"]:
        yield
        return
    start, t0, finished = time.time(), time.perf_counter(), False

    def write():
        runs = json.loads(path.read_text())["runs"] if path.exists() else []
        runs.append({"start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start)),
                     "seconds": round(time.perf_counter() - t0, 1), "finished": finished, **provenance})
        write_json(path, {"runs": runs, "seconds": round(sum(r["seconds"] for r in runs), 1)})

    try:
        yield
        finished = True
    finally:
        write()


def job_wall_time(folder: Path) -> float | None:
    """The seconds recorded by :func:`wall_time_record` for one job (``None``: none recorded)."""
    path = Path(folder) / "wall_time.json"
    return float(json.loads(path.read_text())["seconds"]) if path.exists() else None


# --- episode files -----------------------------------------------------------------------------
def read_episodes(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return json.loads(path.read_text())["episodes"]


def write_episodes(path: Path, episodes: list[dict], meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({**meta, "episodes": episodes}, indent=0))

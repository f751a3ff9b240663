"""The stages the recipes chain: data, pretraining, finetuning, evaluation, report.

Each stage is a plain function over an OmegaConf config, so ``quickstart`` (all stages),
``pretrain``, ``finetune``, ``evaluate`` and ``ablate`` share one implementation.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl._utils import timeit

from recipes.common import builders, report
from jopat_rl.training.distributed import DistInfo
from recipes.common.checks import train_config


def make_data(cfg, *, demos: bool = True, videos: bool = True, batch_size: int, progress: bool = True):
    """Replay buffers for ``data.kind``: ``metaworld`` (default, no download), ``synthetic``,
    ``video_folder`` (action-free, LK tracks) or ``lerobot`` (demonstrations, LK tracks)."""
    d = cfg.data
    kind = d.get("kind", "metaworld")
    if kind == "synthetic":
        return builders.make_synthetic_data(cfg_model(cfg), int(d.get("num_samples", 64)), batch_size, seed=d.seed)
    if kind in ("video_folder", "lerobot"):
        with timeit("data"):
            return builders.make_folder_data(kind, dict(OmegaConf.to_container(d, resolve=True)), cfg_model(cfg),
                                             cfg.work_dir, batch_size, action_free=not demos, progress=progress)
    from jopat_rl.data.windows import WindowSpec

    model_cfg = cfg_model(cfg)
    with timeit("data"):
        return builders.make_metaworld_data(
            task=d.task if demos else None, num_demos=d.num_demos if demos else 0,
            video_tasks=list(d.video_tasks) if videos else [], videos_per_task=d.videos_per_task if videos else 0,
            steps=d.steps, camera=d.camera, image_size=model_cfg.image_size, grid_size=model_cfg.track_grid[0],
            work_dir=cfg.work_dir, batch_size=batch_size, spec=WindowSpec.from_config(model_cfg), seed=d.seed,
            noise=d.noise, progress=progress)


def cfg_model(cfg, **extra):
    """``JOPATConfig.<model.preset>(**model)``: ``preset`` is ``tiny`` (default, CPU) or ``paper``."""
    from jopat_rl import JOPATConfig

    d = {**OmegaConf.to_container(cfg.model, resolve=True), **extra}
    preset = d.pop("preset", "tiny")
    return getattr(JOPATConfig, preset)(**d)


def pretrain(cfg, data, run_dir: Path, logger=None, dist_info: DistInfo = DistInfo(), model_cfg=None,
             progress: bool = True):
    """Action-free pretraining: every sample has ``is_action_free=True`` (action branch masked)."""
    from jopat_rl.training import train

    model_cfg = model_cfg or cfg_model(cfg)
    model = builders.make_model(model_cfg, seed=cfg.seed)
    tc = train_config(cfg.pretrain, cfg.seed)
    with timeit("pretrain"):
        res = train(model, data.sampler("video"), tc, run_dir, name="pretrain", logger=logger, dist_info=dist_info,
                    recipe_config=OmegaConf.to_container(cfg, resolve=True), progress=progress)
    return res


def finetune(cfg, data, run_dir: Path, init_from=None, logger=None, dist_info: DistInfo = DistInfo(), model_cfg=None,
             progress: bool = True):
    """All branches on demonstrations, optionally mixed with action-free video (``finetune.demo_fraction``)."""
    from jopat_rl.training import train

    model_cfg = model_cfg or cfg_model(cfg)
    use_ema = bool(cfg.finetune.get("use_ema", True))
    model = builders.make_model(model_cfg, init_from=init_from, use_ema=use_ema, demo_actions=data.demo_actions,
                                seed=cfg.seed)
    tc = train_config(cfg.finetune, cfg.seed)
    frac = float(cfg.finetune.get("demo_fraction", 1.0))
    sampler = data.sampler("mixed" if frac < 1.0 else "demo", demo_fraction=frac, batch_size=cfg.finetune.batch_size)
    with timeit("finetune"):
        res = train(model, sampler, tc, run_dir, name="finetune", logger=logger, dist_info=dist_info,
                    recipe_config=OmegaConf.to_container(cfg, resolve=True), progress=progress)
    return res


def evaluate_model(cfg, model, video_dir: Path | None = None, progress: bool = False):
    """Success on the held-out ``eval.seeds`` (``eval.episodes`` per seed) with the EMA model."""
    from jopat_rl.evaluation import evaluate

    factory = builders.make_eval_env_factory(model.cfg, cfg.data.camera, cfg.eval.max_steps)
    policy = builders.make_policy(model, seed=cfg.seed)
    with timeit("evaluate"):
        rep = evaluate(policy, factory, episodes=cfg.eval.episodes, seeds=list(cfg.eval.seeds), tasks=[cfg.data.task],
                       num_envs=int(cfg.eval.get("num_envs", 1)), parallel=False, progress=progress,
                       frames_per_batch=int(cfg.eval.max_steps))
    return rep[cfg.data.task]


def baselines(cfg):
    with timeit("baselines"):
        return builders.evaluate_baselines(cfg.data.task, list(cfg.eval.seeds), cfg.eval.episodes, cfg.eval.max_steps,
                                           random_episodes=cfg.eval.baseline_episodes)


def write_report(cfg, run_dir: Path, model, results: dict, histories: dict, extra: dict | None = None,
                 video: bool = True) -> dict:
    """metrics.json, loss_curves.png, success_table.md, tracks_heldout.png, rollout.mp4."""
    run_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    files["loss_curves"] = str(report.plot_loss_curves(histories, run_dir / "loss_curves.png",
                                                       title=f"JOPAT tiny on {cfg.data.task}"))
    table = report.success_table(results)
    (run_dir / "success_table.md").write_text(
        f"Held-out seeds {list(cfg.eval.seeds)}, {cfg.eval.max_steps} steps max per episode.\n\n{table}\n")
    files["success_table"] = str(run_dir / "success_table.md")
    if model.cfg.has_track:
        from jopat_rl.data.windows import WindowSpec

        win = builders.held_out_window(cfg.data.task, cfg.data.camera, model.cfg.image_size, model.cfg.track_grid[0],
                                       cfg.data.steps, seed=int(cfg.eval.seeds[0]), work_dir=cfg.work_dir,
                                       anchor=int(cfg.eval.get("overlay_anchor", 10)),
                                       spec=WindowSpec.from_config(model.cfg))
        p = report.plot_track_overlay(model, win, run_dir / "tracks_heldout.png",
                                      title=f"{cfg.data.task}, held-out seed {cfg.eval.seeds[0]}")
        files["tracks_heldout"] = str(p)
    if video:
        factory = builders.make_eval_env_factory(model.cfg, cfg.data.camera, cfg.eval.max_steps)
        env = factory(task=cfg.data.task, seed=int(cfg.eval.seeds[0]))
        try:
            files["rollout_video"] = report.record_rollout_video(builders.make_policy(model, seed=cfg.seed), env,
                                                                 run_dir / "rollout.mp4", cfg.eval.max_steps)
        finally:
            env.close()
    metrics = {
        "task": cfg.data.task,
        "eval_seeds": list(cfg.eval.seeds),
        "results": {k: v.as_dict() for k, v in results.items()},
        "train": {k: {"steps": len(h), "final_loss_mean_last50": (sum(r["loss"] for r in h[-50:]) / max(1, len(h[-50:])))
                      if h else None} for k, h in histories.items()},
        "timings_s": {k: round(v, 1) for k, v in timeit.todict(percall=False).items()},
        "files": files,
        "config": OmegaConf.to_container(cfg, resolve=True),
        **(extra or {}),
    }
    report.write_json(run_dir / "metrics.json", metrics)
    files["metrics"] = str(run_dir / "metrics.json")
    return metrics


def summary_lines(results: dict) -> list[str]:
    out = []
    for name, r in results.items():
        lo, hi = r.ci95
        out.append(f"  {name:<22} {100 * r.success_rate:5.1f}%  95% CI [{100 * lo:5.1f}, {100 * hi:5.1f}]  "
                   f"({r.successes}/{r.episodes}, mean length {r.mean_length:.0f})")
    return out


def set_threads(cfg) -> None:
    n = int(cfg.get("num_threads", 0) or 0)
    if n > 0:
        torch.set_num_threads(n)


@contextlib.contextmanager
def training_run(cfg, utils):
    """The set-up the pretrain and finetune recipes share, as ``(dist_info, run_dir, logger, data)``.

    The config is validated before anything else; the process group is torn down however
    the run ends.
    """
    from jopat_rl.training import cleanup_distributed, init_distributed

    utils.validate(cfg)
    timeit.reset()
    set_threads(cfg)
    dist_info = init_distributed(cfg.ddp.backend)
    try:
        yield dist_info, utils.make_run_dir(cfg), utils.make_logger(cfg, dist_info), utils.make_data(cfg)
    finally:
        cleanup_distributed()

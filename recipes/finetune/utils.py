"""``make_*`` builders and the config check of the finetuning recipe."""

from __future__ import annotations

from pathlib import Path

from jopat_rl.loggers import make_logger as _make_logger
from recipes.common import checks, stages
from recipes.common.recipe_config import Checker


def validate(cfg) -> None:
    c = Checker(cfg, "recipes/finetune/config.yaml")
    checks.check_common(c)
    checks.check_model(c)
    checks.check_data(c, need_demos=True, need_video=False)
    checks.check_stage(c, "finetune")
    frac = c.number("finetune.demo_fraction", 0.0, 1.0, strict_min=True)
    if frac is not None and frac < 1.0 and not c.get("data.video_tasks", []):
        c.add("finetune.demo_fraction < 1 mixes in action-free video: set data.video_tasks and data.videos_per_task")
    if c.get("init_from", None) is not None:
        c.path("init_from", "file_or_dir",
               " (a checkpoint from recipes/pretrain: run_dir/model_ema/, run_dir/model_ema.pt or checkpoints/ckpt_*.pt)")
    from jopat_rl.training.checkpoint import REINIT_GROUPS

    reinit = c.get("init_from_reinit", None) or []
    if isinstance(reinit, str) or not all(g in REINIT_GROUPS for g in reinit):
        c.add(f"init_from_reinit: expected a list of {sorted(REINIT_GROUPS)} (e.g. init_from_reinit=[action]), "
              f"got {reinit!r}")
    if c.get("eval.episodes", 0):
        checks.check_eval(c)
    c.raise_if_any()


def make_logger(cfg, dist_info):
    return _make_logger(cfg.logger, cfg.run_dir, "finetune") if dist_info.is_main else None


def make_data(cfg):
    bs = cfg.finetune.batch_size
    return stages.make_data(cfg, demos=True, videos=bool(cfg.data.video_tasks), batch_size=bs, progress=cfg.progress)


def make_run_dir(cfg) -> Path:
    p = Path(cfg.run_dir)
    p.mkdir(parents=True, exist_ok=True)
    return p

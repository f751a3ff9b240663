"""``make_*`` builders and the config check of the quickstart (thin wrappers over the package)."""

from __future__ import annotations

from pathlib import Path

from jopat_rl.loggers import make_logger as _make_logger
from recipes.common import checks, stages
from recipes.common.recipe_config import Checker


def validate(cfg) -> None:
    """Every check that can fail, before any simulator rollout or training step."""
    c = Checker(cfg, "recipes/quickstart/config.yaml")
    checks.check_common(c)
    checks.check_model(c)
    checks.check_data(c, need_demos=True, need_video=True)
    checks.check_stage(c, "pretrain")
    checks.check_stage(c, "finetune")
    c.number("finetune.demo_fraction", 0.0, 1.0, strict_min=True)
    checks.check_eval(c)
    c.raise_if_any()


def make_logger(cfg):
    return _make_logger(cfg.logger, cfg.run_dir, "quickstart")


def make_data(cfg):
    bs = max(cfg.pretrain.batch_size, cfg.finetune.batch_size)
    return stages.make_data(cfg, batch_size=bs, progress=cfg.progress)


def make_run_dir(cfg) -> Path:
    p = Path(cfg.run_dir)
    p.mkdir(parents=True, exist_ok=True)
    return p

"""``make_*`` builders and the config check of the ablation recipe."""

from __future__ import annotations

from pathlib import Path

from jopat_rl.config import VARIANTS
from recipes.common import checks, stages
from recipes.common.recipe_config import Checker

ARMS = ("pretrained", "scratch")


def validate(cfg) -> None:
    c = Checker(cfg, "recipes/ablate/config.yaml")
    checks.check_common(c)
    checks.check_model(c)
    variants = c.get("variants")
    if variants is not None:
        bad = [v for v in variants if v not in VARIANTS]
        if bad or not len(variants):
            c.add(f"variants: expected a non-empty list of {list(VARIANTS)}, got {list(variants)}")
    arms = c.get("arms")
    if arms is not None and (not len(arms) or any(a not in ARMS for a in arms)):
        c.add(f"arms: expected a non-empty list of {list(ARMS)}, got {list(arms)}")
    need_video = arms is not None and "pretrained" in arms
    checks.check_data(c, need_demos=True, need_video=need_video)
    checks.check_stage(c, "pretrain")
    checks.check_stage(c, "finetune")
    checks.check_eval(c)
    c.raise_if_any()


def make_data(cfg):
    bs = max(cfg.pretrain.batch_size, cfg.finetune.batch_size)
    return stages.make_data(cfg, demos=True, videos="pretrained" in cfg.arms, batch_size=bs, progress=cfg.progress)


def make_run_dir(cfg) -> Path:
    p = Path(cfg.run_dir)
    p.mkdir(parents=True, exist_ok=True)
    return p

"""``make_*`` builders and the config check of the pretraining recipe."""

from __future__ import annotations

from pathlib import Path

from jopat_rl.loggers import make_logger as _make_logger
from recipes.common import checks, stages
from recipes.common.recipe_config import Checker


def validate(cfg) -> None:
    c = Checker(cfg, "recipes/pretrain/config.yaml")
    checks.check_common(c)
    checks.check_model(c)
    checks.check_data(c, need_demos=False, need_video=True)
    checks.check_stage(c, "pretrain")
    c.choice("ddp.backend", ("auto", "gloo", "nccl"))
    if c.get("model.latent_encoder", "pooled_pixels") == "sdxl_vae":
        c.path("model.latent_encoder_path", "dir", " (a local diffusers AutoencoderKL folder)")
    c.raise_if_any()


def make_logger(cfg, dist_info):
    return _make_logger(cfg.logger, cfg.run_dir, "pretrain") if dist_info.is_main else None


def make_data(cfg):
    return stages.make_data(cfg, demos=False, videos=True, batch_size=cfg.pretrain.batch_size,
                            progress=cfg.progress)


def make_run_dir(cfg) -> Path:
    p = Path(cfg.run_dir)
    p.mkdir(parents=True, exist_ok=True)
    return p

"""The config check and the data of the pretraining recipe."""

from __future__ import annotations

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


def make_data(cfg):
    """The action-free video buffer, built for the global ``pretrain.batch_size``."""
    return stages.make_data(cfg, demos=False, videos=True, batch_size=cfg.pretrain.batch_size,
                            progress=cfg.progress)

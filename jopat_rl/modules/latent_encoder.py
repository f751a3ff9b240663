"""Frozen target encoders E_o for the future visual latents, and the 2-frame latent patchifier.

* :class:`SDXLVAELatentEncoder`: the paper's frozen SDXL VAE through diffusers'
  ``AutoencoderKL``, loaded from a local diffusers folder (never downloaded), applying the
  VAE's ``scaling_factor`` (0.13025 for SDXL). 224x224 frames give 4x28x28 latents.
* :class:`PooledPixelLatentEncoder`: the weight-free default, so everything runs without a
  download. Each 8x8 pixel block becomes 4 channels: its mean R, G and B mapped to [-1, 1],
  and 4x the standard deviation of its luminance (local texture). Same 4x28x28 shape, no
  parameters, deterministic. It carries colour layout and texture but none of a VAE's
  semantics; use the SDXL VAE for paper-faithful runs.

:class:`LatentPatchifier` turns the ``[B, F, C, h, w]`` latent window into tokens with a
Conv3d of ``latent_patch`` over (time, h, w); :class:`LatentHead` decodes tokens back into
latent-noise predictions of the same shape.
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F
from torch import nn

from jopat_rl.config import JOPATConfig
from jopat_rl.modules.patching import patch_embed, unpatchify_3d


class PooledPixelLatentEncoder(nn.Module):
    """Weight-free stand-in for the SDXL VAE: ``uint8 [B, 3, H, W] -> [B, 4, H/8, W/8]``."""

    def __init__(self, downsample: int = 8):
        super().__init__()
        self.downsample = downsample
        self.register_buffer("luma", torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1), persistent=False)

    @torch.no_grad()
    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        d = self.downsample
        mean = F.avg_pool2d(x, d) * 2 - 1
        y = (x * self.luma).sum(1, keepdim=True)
        std = (F.avg_pool2d(y * y, d) - F.avg_pool2d(y, d) ** 2).clamp(min=0).sqrt()
        return torch.cat([mean, 4 * std], dim=1)


class SDXLVAELatentEncoder(nn.Module):
    """Frozen diffusers ``AutoencoderKL`` from a local folder; returns ``mean * scaling_factor``."""

    def __init__(self, path: str | os.PathLike, subfolder: str | None = None):
        super().__init__()
        from diffusers import AutoencoderKL

        if not os.path.isdir(path):
            raise FileNotFoundError(f"latent_encoder_path {path!r} is not a local diffusers folder")
        self.vae = AutoencoderKL.from_pretrained(path, subfolder=subfolder, local_files_only=True).eval()
        self.vae.requires_grad_(False)
        self.scaling_factor = float(self.vae.config.scaling_factor)

    def train(self, mode: bool = True):  # frozen: always in eval mode
        return super().train(False)

    @torch.no_grad()
    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        dist = self.vae.encode(x * 2 - 1).latent_dist
        # The mean, not a sample: the regression target should not carry VAE noise.
        return dist.mean * self.scaling_factor


def make_latent_encoder(cfg: JOPATConfig) -> nn.Module:
    if cfg.latent_encoder == "sdxl_vae":
        return SDXLVAELatentEncoder(cfg.latent_encoder_path)
    return PooledPixelLatentEncoder(cfg.latent_downsample)


class LatentPatchifier(nn.Module):
    """``[B, F, C, h, w] -> [B, L_o, D]`` with a Conv3d of kernel = stride = ``latent_patch``."""

    def __init__(self, cfg: JOPATConfig):
        super().__init__()
        self.conv = nn.Conv3d(cfg.latent_channels, cfg.hidden_dim, kernel_size=cfg.latent_patch, stride=cfg.latent_patch)

    def forward(self, latent: torch.Tensor, gemm: bool = False) -> torch.Tensor:
        """``gemm=True``: the same map as one GEMM (see :func:`~jopat_rl.modules.patching.patch_embed`)."""
        return patch_embed(self.conv, latent.transpose(1, 2), gemm)


class LatentHead(nn.Module):
    """``[B, L_o, D] -> [B, F, C, h, w]``: a zero-initialised linear layer per patch, then unpatchify."""

    def __init__(self, cfg: JOPATConfig):
        super().__init__()
        self.cfg = cfg
        pt, ph, pw = cfg.latent_patch
        self.linear = nn.Linear(cfg.hidden_dim, cfg.latent_channels * pt * ph * pw)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        size = (cfg.latent_frames, cfg.latent_size, cfg.latent_size)
        return unpatchify_3d(self.linear(tokens), cfg.latent_patch, size).transpose(1, 2)


__all__ = [
    "PooledPixelLatentEncoder",
    "SDXLVAELatentEncoder",
    "make_latent_encoder",
    "LatentPatchifier",
    "LatentHead",
]

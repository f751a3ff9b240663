"""Frozen target encoders E_o for the future visual latents, and the 2-frame latent patchifier.

* :class:`SDXLVAELatentEncoder`: the paper's frozen SDXL VAE, diffusers' ``AutoencoderKL``
  loaded from a local diffusers folder (``config.json`` + ``diffusion_pytorch_model.safetensors``
  of ``stabilityai/sdxl-vae``; never downloaded here, see :mod:`jopat_rl.pretrained_weights`). What it does,
  and why:

  - inputs: uint8 frames (or floats in [0, 1]) mapped to **[-1, 1]**, the range the VAE was
    trained on;
  - output: the posterior **mean** times the VAE's ``scaling_factor``, read from its
    ``config.json`` and checked to be SDXL's **0.13025** (it scales the latents to about unit
    variance, the scale the diffusion noise schedule assumes). The mean, not a sample: the latent
    is a regression target, and a sample would add the VAE's posterior noise to it (a different
    target at every step for the same frame) without adding information; the paper does not say
    which it uses;
  - dtype: **fp32 or bf16, never fp16**: the SDXL VAE's activations overflow fp16's range and
    the latents come out NaN (the reason ``madebyollin/sdxl-vae-fp16-fix`` exists). fp16 is refused
    with a clear error; the encoder runs in its parameters' dtype with autocast off, so a caller's
    autocast never changes it, and returns fp32;
  - shape: 224x224 frames give **4x28x28** latents (8x downsampling, 4 channels). The folder's
    config is checked against ``JOPATConfig.latent_channels`` / ``latent_downsample`` and one frame
    is encoded at load time to check the shape against ``latent_size``, so a wrong VAE fails at
    construction with the key and the numbers, not as a shape error inside the loss.
* :class:`PooledPixelLatentEncoder`: the weight-free stand-in (``latent_encoder="pooled_pixels"``,
  :meth:`JOPATConfig.paper_architecture` and ``tiny``), so everything runs without a download.
  Each 8x8 pixel block becomes 4 channels: its mean R, G and B mapped to [-1, 1], and 4x the
  standard deviation of its luminance (local texture). Same 4x28x28 shape, no parameters,
  deterministic. It carries colour layout and texture but none of a VAE's semantics; results
  made with it are not the paper's.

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


SDXL_SCALING_FACTOR = 0.13025
_FP16_REFUSED = ("the SDXL VAE overflows to NaN in float16; run it in float32 or bfloat16 "
                 "(it always runs with autocast off, in its parameters' dtype)")


def _check_dtype(dtype: torch.dtype, where: str) -> None:
    if dtype == torch.float16:
        raise ValueError(f"{where}: got torch.float16, but {_FP16_REFUSED}")
    if dtype not in (torch.float32, torch.bfloat16):
        raise ValueError(f"{where}: expected torch.float32 or torch.bfloat16, got {dtype}")


class SDXLVAELatentEncoder(nn.Module):
    """Frozen diffusers ``AutoencoderKL`` from a local folder: ``uint8 [B, 3, H, W] -> [B, 4, H/8, W/8]``,
    the posterior mean times ``scaling_factor`` (module docstring: why, and the checks made at load).

    ``expected``: ``(latent_channels, latent_size, image_size)`` of the model config, checked at load
    time (``make_latent_encoder`` passes the config's). ``dtype``: float32 (default) or bfloat16.

    Examples:
        >>> import tempfile, torch
        >>> from diffusers import AutoencoderKL
        >>> folder = tempfile.mkdtemp()
        >>> AutoencoderKL(block_out_channels=(8, 8, 8, 8), norm_num_groups=4, layers_per_block=1,
        ...               down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
        ...               latent_channels=4, scaling_factor=0.13025).save_pretrained(folder)
        >>> enc = SDXLVAELatentEncoder(folder, expected=(4, 8, 64))
        >>> enc(torch.zeros(2, 3, 64, 64, dtype=torch.uint8)).shape
        torch.Size([2, 4, 8, 8])
    """

    def __init__(self, path: str | os.PathLike, subfolder: str | None = None, *,
                 expected: tuple[int, int, int] | None = None, dtype: torch.dtype = torch.float32):
        super().__init__()
        from diffusers import AutoencoderKL

        _check_dtype(dtype, "SDXLVAELatentEncoder dtype")
        if not os.path.isdir(path):
            raise FileNotFoundError(f"latent_encoder_path {str(path)!r} is not a local diffusers folder "
                                    f"(config.json + diffusion_pytorch_model.safetensors of stabilityai/sdxl-vae; "
                                    f"python -m jopat_rl.pretrained_weights)")
        # safetensors only (no pickle); the dtype at load, as diffusers asks (not a later .to(dtype))
        self.vae = AutoencoderKL.from_pretrained(path, subfolder=subfolder, local_files_only=True,
                                                 use_safetensors=True, torch_dtype=dtype).eval()
        self.vae.requires_grad_(False)
        self.scaling_factor = float(self.vae.config.scaling_factor)
        if abs(self.scaling_factor - SDXL_SCALING_FACTOR) > 1e-6:
            raise ValueError(f"latent_encoder_path {str(path)!r}: config.json scaling_factor is "
                             f"{self.scaling_factor}, expected the SDXL VAE's {SDXL_SCALING_FACTOR}")
        if expected is not None:
            self._check_shape(path, *expected)

    def _check_shape(self, path, channels: int, size: int, image_size: int) -> None:
        got = tuple(self(torch.zeros(1, 3, image_size, image_size, dtype=torch.uint8)).shape[1:])
        if got != (channels, size, size):
            raise ValueError(
                f"latent_encoder_path {str(path)!r}: a {image_size}x{image_size} frame encodes to {got}, but the "
                f"model config expects (latent_channels, latent_size, latent_size) = {(channels, size, size)}")

    def train(self, mode: bool = True):  # frozen: always in eval mode
        return super().train(False)

    @torch.no_grad()
    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        dtype = next(self.vae.parameters()).dtype
        _check_dtype(dtype, "SDXLVAELatentEncoder parameters")  # e.g. after model.half()
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        with torch.autocast(x.device.type, enabled=False):
            dist = self.vae.encode((x * 2 - 1).to(dtype)).latent_dist
            return dist.mean.float() * self.scaling_factor


def make_latent_encoder(cfg: JOPATConfig) -> nn.Module:
    """The config's frozen target encoder: the SDXL VAE (shape-checked against ``cfg``) or the stand-in."""
    if cfg.latent_encoder == "sdxl_vae":
        return SDXLVAELatentEncoder(cfg.latent_encoder_path,
                                    expected=(cfg.latent_channels, cfg.latent_size, cfg.image_size))
    return PooledPixelLatentEncoder(cfg.latent_downsample)


class LatentPatchifier(nn.Module):
    """``[B, F, C, h, w] -> [B, L_o, D]`` with a Conv3d of kernel = stride = ``patch`` over (time, h, w)."""

    accepts_gemm = True  # forward(x, gemm=True): the sampler's one-GEMM path

    def __init__(self, channels: int, patch: tuple[int, int, int], hidden_dim: int):
        super().__init__()
        self.conv = nn.Conv3d(channels, hidden_dim, kernel_size=tuple(patch), stride=tuple(patch))

    @classmethod
    def from_config(cls, cfg: JOPATConfig) -> LatentPatchifier:
        return cls(cfg.latent_channels, cfg.latent_patch, cfg.hidden_dim)

    def forward(self, latent: torch.Tensor, gemm: bool = False) -> torch.Tensor:
        """``gemm=True``: the same map as one GEMM (see :func:`~jopat_rl.modules.patching.patch_embed`)."""
        return patch_embed(self.conv, latent.transpose(1, 2), gemm)


class LatentHead(nn.Module):
    """``[B, L_o, D] -> [B, F, C, h, w]``: a zero-initialised linear layer per patch, then unpatchify.

    ``frames``, ``channels`` and ``size`` (h = w) are the latent window's; ``patch`` the patchifier's."""

    def __init__(self, frames: int, channels: int, size: int, patch: tuple[int, int, int], hidden_dim: int):
        super().__init__()
        self.frames, self.size, self.patch = frames, size, tuple(patch)
        pt, ph, pw = self.patch
        self.linear = nn.Linear(hidden_dim, channels * pt * ph * pw)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    @classmethod
    def from_config(cls, cfg: JOPATConfig) -> LatentHead:
        return cls(cfg.latent_frames, cfg.latent_channels, cfg.latent_size, cfg.latent_patch, cfg.hidden_dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        size = (self.frames, self.size, self.size)
        return unpatchify_3d(self.linear(tokens), self.patch, size).transpose(1, 2)


__all__ = [
    "SDXL_SCALING_FACTOR",
    "PooledPixelLatentEncoder",
    "SDXLVAELatentEncoder",
    "make_latent_encoder",
    "LatentPatchifier",
    "LatentHead",
]

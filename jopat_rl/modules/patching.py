"""Pure reshape helpers shared by the latent and track branches (inverse of each other)."""

from __future__ import annotations

import torch


def patchify_3d(x: torch.Tensor, patch: tuple[int, int, int]) -> torch.Tensor:
    """``[B, C, T, H, W] -> [B, L, C*pt*ph*pw]``, tokens in (t, h, w) raster order like ``Conv3d``."""
    b, c, t, h, w = x.shape
    pt, ph, pw = patch
    x = x.view(b, c, t // pt, pt, h // ph, ph, w // pw, pw)
    x = x.permute(0, 2, 4, 6, 1, 3, 5, 7)  # b, nt, nh, nw, c, pt, ph, pw
    return x.reshape(b, (t // pt) * (h // ph) * (w // pw), c * pt * ph * pw)


def unpatchify_3d(tokens: torch.Tensor, patch: tuple[int, int, int], size: tuple[int, int, int]) -> torch.Tensor:
    """``[B, L, C*pt*ph*pw] -> [B, C, T, H, W]`` for ``size = (T, H, W)``."""
    b = tokens.shape[0]
    pt, ph, pw = patch
    t, h, w = size
    c = tokens.shape[-1] // (pt * ph * pw)
    x = tokens.view(b, t // pt, h // ph, w // pw, c, pt, ph, pw)
    x = x.permute(0, 4, 1, 5, 2, 6, 3, 7)  # b, c, nt, pt, nh, ph, nw, pw
    return x.reshape(b, c, t, h, w)


__all__ = ["patchify_3d", "unpatchify_3d"]

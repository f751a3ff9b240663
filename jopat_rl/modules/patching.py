"""3-D patching shared by the latent and track branches.

:func:`patchify_3d` and :func:`unpatchify_3d` are inverse reshapes. Each docstring gives the
einops ``rearrange`` pattern it implements; they are written as ``view`` + ``permute`` because
the sampler calls them at every denoising step, where einops' per-call overhead shows.
:func:`patch_embed` evaluates a patch-embedding ``Conv3d`` (kernel = stride) either as the
convolution itself or as :func:`patchify_3d` plus one GEMM with the same weights.

Examples:
    >>> import torch
    >>> x = torch.randn(2, 3, 4, 10, 10)
    >>> tokens = patchify_3d(x, (2, 5, 5))
    >>> tokens.shape
    torch.Size([2, 8, 150])
    >>> torch.equal(unpatchify_3d(tokens, (2, 5, 5), (4, 10, 10)), x)
    True
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def patchify_3d(x: torch.Tensor, patch: tuple[int, int, int]) -> torch.Tensor:
    """``[B, C, T, H, W] -> [B, L, C*pt*ph*pw]``, tokens in (t, h, w) raster order like ``Conv3d``.

    ``rearrange(x, "b c (t pt) (h ph) (w pw) -> b (t h w) (c pt ph pw)")``.
    """
    b, c, t, h, w = x.shape
    pt, ph, pw = patch
    x = x.view(b, c, t // pt, pt, h // ph, ph, w // pw, pw)
    x = x.permute(0, 2, 4, 6, 1, 3, 5, 7)  # b, nt, nh, nw, c, pt, ph, pw
    return x.reshape(b, (t // pt) * (h // ph) * (w // pw), c * pt * ph * pw)


def unpatchify_3d(tokens: torch.Tensor, patch: tuple[int, int, int], size: tuple[int, int, int]) -> torch.Tensor:
    """``[B, L, C*pt*ph*pw] -> [B, C, T, H, W]`` for ``size = (T, H, W)``.

    ``rearrange(tokens, "b (t h w) (c pt ph pw) -> b c (t pt) (h ph) (w pw)")``.
    """
    b = tokens.shape[0]
    pt, ph, pw = patch
    t, h, w = size
    c = tokens.shape[-1] // (pt * ph * pw)
    x = tokens.view(b, t // pt, h // ph, w // pw, c, pt, ph, pw)
    x = x.permute(0, 4, 1, 5, 2, 6, 3, 7)  # b, c, nt, pt, nh, ph, nw, pw
    return x.reshape(b, c, t, h, w)


def patch_embed(conv: nn.Conv3d, x: torch.Tensor, gemm: bool = False) -> torch.Tensor:
    """Tokens ``[B, L, D]`` of a kernel = stride ``conv`` over ``x [B, C, T, H, W]``, (t, h, w) order.

    ``gemm=False`` runs the ``Conv3d`` (the training path). ``gemm=True`` computes the same linear
    map as ``patchify_3d`` plus one ``F.linear`` with the conv's weights: equal up to float rounding
    (the reductions run in another order) and cheaper at small batch, which is why the sampler's
    inference path uses it; training keeps the convolution, and so its exact numbers.
    """
    if gemm:
        return F.linear(patchify_3d(x, conv.kernel_size), conv.weight.flatten(1), conv.bias)
    return conv(x).flatten(2).transpose(1, 2)


__all__ = ["patchify_3d", "unpatchify_3d", "patch_embed"]

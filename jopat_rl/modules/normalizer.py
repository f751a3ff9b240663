"""Affine normalisation with its statistics stored as buffers, so they travel with the weights.

Actions are mapped to [-1, 1] from their per-dimension min and max (as Diffusion Policy
does), which is what the sampler's ``clip_action=1`` assumes. Statistics are set once from
data with :meth:`Normalizer.fit` or :meth:`Normalizer.set_stats` and saved in the
``state_dict`` of the world model (and so of the policy).
"""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """``normalize(x) = (x - loc) / scale`` per last-dim feature."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    @torch.no_grad()
    def set_stats(self, minimum: torch.Tensor, maximum: torch.Tensor) -> Normalizer:
        minimum = torch.as_tensor(minimum, dtype=torch.float32).reshape(-1)
        maximum = torch.as_tensor(maximum, dtype=torch.float32).reshape(-1)
        if minimum.shape != self.loc.shape or maximum.shape != self.loc.shape:
            raise ValueError(
                f"normaliser stats: expected shape {list(self.loc.shape)}, got min {list(minimum.shape)} "
                f"and max {list(maximum.shape)}"
            )
        if not (torch.isfinite(minimum).all() and torch.isfinite(maximum).all()):
            raise ValueError("normaliser stats contain NaN or inf")
        self.loc.copy_((maximum + minimum) / 2)
        # Constant dimensions keep scale 1 so they map to 0 instead of exploding.
        half = (maximum - minimum) / 2
        self.scale.copy_(torch.where(half > self.eps, half, torch.ones_like(half)))
        return self

    def fit(self, data: torch.Tensor) -> Normalizer:
        """Min/max over every dim but the last."""
        flat = data.reshape(-1, data.shape[-1]).float()
        return self.set_stats(flat.min(0).values, flat.max(0).values)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.loc


__all__ = ["Normalizer"]

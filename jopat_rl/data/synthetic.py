"""Synthetic, learnable training batches with the key layout of :mod:`jopat_rl.keys`.

For smoke tests, the demo and overfitting checks: no simulator or dataset needed. Images
show a per-sample coloured square, actions are smooth sinusoids, tracks move the query grid at a constant
velocity, and visibility is a deterministic function of the sample and grid position.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from jopat_rl import JOPATConfig


def _scenes(batch: int, frames: int, size: int, g: torch.Generator) -> torch.Tensor:
    """Distinct per-sample frames: a coloured background and a bright square that moves.

    (Pure noise images would all look alike to a CNN with global pooling.)
    """
    background = torch.rand(batch, 1, 3, 1, 1, generator=g) * 0.6
    colour = torch.rand(batch, 1, 3, 1, 1, generator=g) * 0.5 + 0.5
    corner = torch.randint(0, size // 2, (batch, 2), generator=g)
    ys = torch.arange(size).view(1, 1, 1, size, 1)
    xs = torch.arange(size).view(1, 1, 1, 1, size)
    frames_idx = torch.arange(frames).view(1, frames, 1, 1, 1)
    y0 = corner[:, 0].view(-1, 1, 1, 1, 1) + frames_idx
    x0 = corner[:, 1].view(-1, 1, 1, 1, 1) + frames_idx
    inside = (ys >= y0) & (ys < y0 + size // 3) & (xs >= x0) & (xs < x0 + size // 3)
    img = torch.where(inside, colour, background) + torch.rand(batch, frames, 3, size, size, generator=g) * 0.1
    return (img.clamp(0, 1) * 255).to(torch.uint8)


def make_synthetic_batch(cfg: JOPATConfig, batch: int = 4, seed: int = 0, action_free: torch.Tensor | None = None) -> TensorDict:
    """A structured, learnable batch: each sample has its own image, smooth actions and tracks.

    Visibility is a deterministic function of the sample and the grid position, so a model
    that memorises the batch can reach ~100% visibility accuracy.
    """
    g = torch.Generator().manual_seed(seed)
    s, k, hp = cfg.image_size, cfg.action_horizon, cfg.track_horizon
    gh, gw = cfg.track_grid
    pixels = _scenes(batch, cfg.obs_history, s, g)
    future = _scenes(batch, cfg.latent_frames, s, g)
    phase = torch.rand(batch, 1, 1, generator=g) * 2 * math.pi
    steps = torch.linspace(0, 1, k).view(1, k, 1)
    dims = torch.arange(cfg.action_dim).view(1, 1, -1)
    action = 0.8 * torch.sin(phase + 3 * steps + dims)
    ys, xs = torch.meshgrid(torch.linspace(0.1, 0.9, gh), torch.linspace(0.1, 0.9, gw), indexing="ij")
    grid = torch.stack([xs, ys], -1).reshape(1, 1, -1, 2) * s
    tsteps = torch.linspace(1, hp, hp).view(1, hp, 1, 1) / hp
    velocity = (torch.rand(batch, 1, 1, 2, generator=g) - 0.5) * 0.3 * s
    tracks = grid + velocity * tsteps
    cut = torch.rand(batch, 1, 1, generator=g) * 0.6 + 0.2
    visibility = (grid[..., 0] / s < cut).expand(batch, hp, gh * gw).clone()
    td = TensorDict(
        {
            "pixels_history": pixels,
            "future_pixels": future,
            "tracks": tracks.float(),
            "visibility": visibility,
            "action_chunk": action.float(),
        },
        batch_size=[batch],
    )
    if cfg.state_dim:
        td["state"] = torch.randn(batch, cfg.state_dim, generator=g)
    if action_free is not None:
        td["is_action_free"] = action_free
    return td

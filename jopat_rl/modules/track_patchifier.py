"""Track-as-video encoder E_p and the track decoders D_p (coordinates) and D_v (visibility).

This is new in JOPAT (section 3.2 of the paper). Tracks ``[B, H_p, N, 2]`` in normalised
image coordinates are laid back on their ``H_g x W_g`` query grid as a 2-channel video
``[B, 2, H_p, H_g, W_g]`` and patchified with a Conv3d of patch ``(2, 5, 5)``.

The paper's horizon H_p = 19 is odd while the time patch is 2, so the last step is
replicated ``track_time_padding`` times before the Conv3d (19 + 1 = 20 = 10 x 2) and the
decoders drop the padded steps again: the diffused variable stays exactly ``[H_p, N, 2]``.

Visibility is an output only: :class:`TrackPatchifier` never sees it, so ground-truth
occlusion cannot leak into denoising.

Examples:
    >>> import torch
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import TrackPatchifier, TrackHead, VisibilityHead
    >>> patchifier = TrackPatchifier(horizon=19, grid=(25, 25), patch=(2, 5, 5), time_padding=1, hidden_dim=768)
    >>> tokens = patchifier(torch.zeros(2, 19, 625, 2))
    >>> tokens.shape
    torch.Size([2, 250, 768])
    >>> cfg = JOPATConfig.paper_architecture()  # the same shapes, read from a config
    >>> TrackHead.from_config(cfg)(tokens).shape, VisibilityHead.from_config(cfg)(tokens).shape
    (torch.Size([2, 19, 625, 2]), torch.Size([2, 19, 625]))
"""

from __future__ import annotations

import torch
from torch import nn

from jopat_rl.config import JOPATConfig
from jopat_rl.modules.patching import patch_embed, unpatchify_3d
from jopat_rl.validation import check_shape


def tracks_to_grid(tracks: torch.Tensor, grid: tuple[int, int], time_padding: int) -> torch.Tensor:
    """``[B, T, N, 2] -> [B, 2, T + pad, H_g, W_g]``, the last step replicated ``pad`` times.

    Query point ``n`` sits at grid row ``n // W_g`` and column ``n % W_g`` (row-major).
    """
    b, t, n, _ = tracks.shape
    if time_padding:
        tracks = torch.cat([tracks, tracks[:, -1:].expand(b, time_padding, n, 2)], dim=1)
    return tracks.permute(0, 3, 1, 2).reshape(b, 2, t + time_padding, grid[0], grid[1])


def track_shapes(cfg: JOPATConfig) -> dict:
    """The track window's shapes in ``cfg``: the keyword arguments of the track modules."""
    return dict(horizon=cfg.track_horizon, grid=tuple(cfg.track_grid), patch=tuple(cfg.track_patch),
                time_padding=cfg.track_time_padding, hidden_dim=cfg.hidden_dim)


class _TrackShapes(nn.Module):
    """The shapes every track module is built from (``from_config`` reads them from a config)."""

    def __init__(self, horizon: int, grid: tuple[int, int], patch: tuple[int, int, int], time_padding: int,
                 hidden_dim: int):
        super().__init__()
        self.horizon, self.grid, self.patch = horizon, tuple(grid), tuple(patch)
        self.time_padding, self.hidden_dim = time_padding, hidden_dim

    @classmethod
    def from_config(cls, cfg: JOPATConfig):
        return cls(**track_shapes(cfg))

    @property
    def num_points(self) -> int:
        return self.grid[0] * self.grid[1]


class TrackPatchifier(_TrackShapes):
    """``tracks [B, H_p, N, 2] -> tokens [B, L_p, D]`` (Conv3d, kernel = stride = ``patch``)."""

    accepts_gemm = True  # forward(x, gemm=True): the sampler's one-GEMM path

    def __init__(self, horizon: int, grid: tuple[int, int], patch: tuple[int, int, int], time_padding: int,
                 hidden_dim: int):
        super().__init__(horizon, grid, patch, time_padding, hidden_dim)
        self.conv = nn.Conv3d(2, hidden_dim, kernel_size=self.patch, stride=self.patch)

    def forward(self, tracks: torch.Tensor, gemm: bool = False) -> torch.Tensor:
        """``gemm=True``: the same map as one GEMM (see :func:`~jopat_rl.modules.patching.patch_embed`)."""
        check_shape("tracks", tracks, (self.horizon, self.num_points, 2))
        g = tracks_to_grid(tracks, self.grid, self.time_padding)
        return patch_embed(self.conv, g, gemm)


class _GridHead(_TrackShapes):
    """Zero-initialised per-patch linear decoder back onto the (padded) track grid."""

    channels = 2

    def __init__(self, horizon: int, grid: tuple[int, int], patch: tuple[int, int, int], time_padding: int,
                 hidden_dim: int):
        super().__init__(horizon, grid, patch, time_padding, hidden_dim)
        pt, ph, pw = self.patch
        self.linear = nn.Linear(hidden_dim, self.channels * pt * ph * pw)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """-> ``[B, H_p, N, channels]`` with the padded steps dropped."""
        size = (self.horizon + self.time_padding, *self.grid)
        x = unpatchify_3d(self.linear(tokens), self.patch, size)  # b, c, T', gh, gw
        x = x[:, :, : self.horizon].flatten(3)  # b, c, H_p, N
        return x.permute(0, 2, 3, 1)


class TrackHead(_GridHead):
    """D_p: track tokens -> coordinate-noise prediction ``[B, H_p, N, 2]``."""

    channels = 2

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.decode(tokens)


class VisibilityHead(_GridHead):
    """D_v: track tokens -> visibility logits ``[B, H_p, N]`` (trained with BCE)."""

    channels = 1

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.decode(tokens).squeeze(-1)


__all__ = ["TrackPatchifier", "TrackHead", "VisibilityHead", "tracks_to_grid", "track_shapes"]

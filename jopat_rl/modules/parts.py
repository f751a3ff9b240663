"""JOPAT's built-in parts (actions, future latents, tracks, visibility) and the variants' presets.

Each part is built from explicit shapes; ``from_config`` reads them from a
:class:`~jopat_rl.JOPATConfig`, and :func:`default_parts` builds the parts of a config's variant
(:data:`~jopat_rl.config.VARIANT_PARTS`) in the model's order. The diffused variables:

=============  ============================  ============================================
part           shape                          normalisation
=============  ============================  ============================================
``action``     ``[B, K, A]``                  min/max -> [-1, 1] (:class:`Normalizer`)
``latent``     ``[B, 2, C, h, w]``            frozen target encoder (VAE scaling factor)
``track``      ``[B, H_p, N, 2]``             pixels -> ``x / image_size * 2 - 1`` (paper), or
                                             the displacement from the query point
                                             ``(x - q) / image_size * 2 * scale``
                                             (:class:`TrackCoordinates`)
=============  ============================  ============================================

plus the visibility logits ``[B, H_p, N]``, an output of the track tokens only.

Examples:
    >>> from jopat_rl import JOPATConfig
    >>> parts = default_parts(JOPATConfig.tiny(variant="track_only"))
    >>> {name: part.num_tokens for name, part in parts.items()}
    {'action': 19, 'track': 40, 'visibility': 0}
    >>> parts["track"].sample_shape
    (19, 100, 2)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from jopat_rl.config import JOPATConfig
from jopat_rl.modules.latent_encoder import LatentHead, LatentPatchifier, make_latent_encoder
from jopat_rl.modules.modality import KeyOf, ModalityPart, masked_mean, optional_mask
from jopat_rl.modules.normalizer import Normalizer
from jopat_rl.modules.track_patchifier import TrackHead, TrackPatchifier, VisibilityHead, track_shapes
from jopat_rl.tracks.grid import query_grid
from jopat_rl.validation import check_finite, check_probability, check_range, check_shape, check_uint8, require

#: Tracks may leave the frame (occluded or out-of-view points), but not by more than this many image
#: sizes: a value beyond it is a unit error (e.g. normalised vs pixels, or a corrupt cache), not a track.
TRACK_RANGE_IMAGES = 4


class ActionPart(ModalityPart):
    """Action chunks ``[B, K, A]``: an MLP tokeniser (one token per step), a zero-initialised linear head,
    and the min/max :class:`Normalizer` (state-dict ``action_norm``) whose statistics travel with the weights.

    Action-free samples (the loss's ``action_free``) get zeros as placeholders and no loss."""

    def __init__(self, horizon: int, dim: int, hidden_dim: int, loss_weight: float = 1.0):
        super().__init__("action", sample_shape=(horizon, dim), num_tokens=horizon, loss_weight=loss_weight,
                         target_key="action_chunk", mask_key="action_mask")
        self.norm = Normalizer(dim)
        self.tokenizer = nn.Sequential(nn.Linear(dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim))
        self.head = nn.Linear(hidden_dim, dim)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    @classmethod
    def from_config(cls, cfg: JOPATConfig) -> ActionPart:
        return cls(cfg.action_horizon, cfg.action_dim, cfg.hidden_dim, cfg.lambda_action)

    def normalize(self, raw):
        return self.norm.normalize(raw)

    def denormalize(self, x):
        return self.norm.denormalize(x)

    def windows(self, td, key):
        k, a = self.sample_shape
        return [(key(self.target_key), self.sample_shape, f"action_horizon (K)={k}, action_dim={a}")]

    def target(self, td: TensorDictBase, key: KeyOf, action_free: torch.Tensor):
        name = key(self.target_key)
        action = require(td, name)
        # Action-free samples may hold NaN placeholders; only labelled actions must be finite.
        check_finite(str(name), action, valid=~action_free)
        action = torch.where(action_free[:, None, None], torch.zeros_like(action), action)
        mask = optional_mask(td, key(self.mask_key), (action_free.shape[0], self.sample_shape[0]), action.device)
        return self.normalize(action.float()), mask & ~action_free[:, None]


class LatentPart(ModalityPart):
    """Future visual latents ``[B, F, C, h, w]`` of the frozen ``target_encoder`` (state-dict
    ``target_encoder``, never trained): a Conv3d patchifier and a per-patch linear head.

    The target is the batch's ``future_latent`` when present (a latent cache), else the encoding of
    its ``future_pixels``."""

    _registered_names = {"target_encoder": "target_encoder"}

    def __init__(self, target_encoder: nn.Module, frames: int, channels: int, size: int, patch: tuple[int, int, int],
                 hidden_dim: int, image_size: int, loss_weight: float = 1.0):
        patch = tuple(patch)
        tokens = (frames // patch[0]) * (size // patch[1]) * (size // patch[2])
        super().__init__("latent", sample_shape=(frames, channels, size, size), num_tokens=tokens,
                         loss_weight=loss_weight, target_key="future_latent", mask_key="future_mask")
        self.image_size = image_size
        self.target_encoder = target_encoder
        self.target_encoder.requires_grad_(False)
        self.tokenizer = LatentPatchifier(channels, patch, hidden_dim)
        self.head = LatentHead(frames, channels, size, patch, hidden_dim)

    @classmethod
    def from_config(cls, cfg: JOPATConfig) -> LatentPart:
        return cls(make_latent_encoder(cfg), cfg.latent_frames, cfg.latent_channels, cfg.latent_size,
                   cfg.latent_patch, cfg.hidden_dim, cfg.image_size, cfg.lambda_latent)

    @torch.no_grad()
    def encode(self, future_pixels: torch.Tensor) -> torch.Tensor:
        """Frozen target latents ``[B, F, C, h, w]`` of ``future_pixels [B, F, 3, H, W]``."""
        frames, s = self.sample_shape[0], self.image_size
        check_shape("future_pixels", future_pixels, (frames, 3, s, s))
        check_uint8("future_pixels", future_pixels)
        z = self.target_encoder(future_pixels.flatten(0, 1))
        return z.view(future_pixels.shape[0], frames, *z.shape[1:])

    def in_keys(self):
        return ("future_pixels",)

    def windows(self, td, key):
        if td.get(key("future_latent"), None) is not None:
            return []
        frames, s = self.sample_shape[0], self.image_size
        return [(key("future_pixels"), (frames, 3, s, s), f"latent_frames={frames}, image_size={s}")]

    def target(self, td, key, action_free):
        latent = td.get(key("future_latent"), None)
        if latent is None:
            latent = self.encode(require(td, key("future_pixels"), " (or give future_latent)"))
        check_shape(str(key("future_latent")), latent, self.sample_shape)
        return latent.float(), optional_mask(td, key(self.mask_key), action_free.shape, latent.device)


class TrackCoordinates(nn.Module):
    """Pixel tracks ``[..., H_p, N, 2]`` <-> the diffused track variable: ``"absolute"`` (the paper,
    ``x / image_size * 2 - 1``) or ``"displacement"`` from the query grid, scaled by ``scale``.

    The query grid is derived from the shapes, so it is a buffer that is not saved."""

    def __init__(self, coordinates: str, image_size: int, grid_side: int, scale: float):
        super().__init__()
        self.coordinates, self.image_size, self.scale = coordinates, image_size, scale
        if coordinates == "displacement":
            self.register_buffer("queries", query_grid(image_size, image_size, grid_side), persistent=False)

    def normalize(self, tracks_px: torch.Tensor) -> torch.Tensor:
        if self.coordinates == "displacement":
            return (tracks_px - self.queries) / self.image_size * (2 * self.scale)
        return tracks_px / self.image_size * 2 - 1

    def denormalize(self, tracks: torch.Tensor) -> torch.Tensor:
        if self.coordinates == "displacement":
            return tracks / (2 * self.scale) * self.image_size + self.queries
        return (tracks + 1) / 2 * self.image_size


def _track_fields(horizon: int, grid: tuple[int, int]) -> str:
    return f"track_horizon (H_p)={horizon}, track_grid={grid} (N={grid[0] * grid[1]})"


class TrackPart(ModalityPart):
    """Point tracks ``[B, H_p, N, 2]`` in pixels: the track-as-video patchifier (or any ``tokenizer`` with
    the same token count), the grid head and the :class:`TrackCoordinates` transform."""

    def __init__(self, horizon: int, grid: tuple[int, int], patch: tuple[int, int, int], time_padding: int,
                 hidden_dim: int, coordinates: TrackCoordinates, tokenizer: nn.Module | None = None,
                 loss_weight: float = 1.0):
        grid, patch = tuple(grid), tuple(patch)
        tokens = ((horizon + time_padding) // patch[0]) * (grid[0] // patch[1]) * (grid[1] // patch[2])
        super().__init__("track", sample_shape=(horizon, grid[0] * grid[1], 2), num_tokens=tokens,
                         loss_weight=loss_weight, target_key="tracks", mask_key="track_mask")
        self.grid = grid
        shapes = dict(horizon=horizon, grid=grid, patch=patch, time_padding=time_padding, hidden_dim=hidden_dim)
        self.tokenizer = TrackPatchifier(**shapes) if tokenizer is None else tokenizer
        self.head = TrackHead(**shapes)
        self.coordinates = coordinates

    @classmethod
    def from_config(cls, cfg: JOPATConfig, tokenizer: nn.Module | None = None) -> TrackPart:
        coords = TrackCoordinates(cfg.track_coordinates, cfg.image_size, cfg.track_grid[0], cfg.track_displacement_scale)
        return cls(**track_shapes(cfg), coordinates=coords, tokenizer=tokenizer, loss_weight=cfg.lambda_track)

    def normalize(self, raw):
        return self.coordinates.normalize(raw)

    def denormalize(self, x):
        return self.coordinates.denormalize(x)

    def windows(self, td, key):
        return [(key(self.target_key), self.sample_shape, _track_fields(self.sample_shape[0], self.grid))]

    def target(self, td, key, action_free):
        name = key(self.target_key)
        tracks = require(td, name)
        s, r = self.coordinates.image_size, TRACK_RANGE_IMAGES
        check_range(str(name), tracks, -r * s, (r + 1) * s,
                    f" (pixels of the {s}x{s} frame, at most {r} image sizes outside it)")
        mask = optional_mask(td, key(self.mask_key), (action_free.shape[0], self.sample_shape[0]), tracks.device)
        return self.normalize(tracks.float()), mask


class VisibilityPart(ModalityPart):
    """Visibility logits ``[B, H_p, N]`` decoded from the track tokens (``source="track"``), trained with
    a BCE on the ``visibility`` labels under the track mask. An output only: the tokeniser never sees
    visibility, so ground-truth occlusion cannot leak into denoising."""

    diffused = False
    source = "track"

    def __init__(self, horizon: int, grid: tuple[int, int], patch: tuple[int, int, int], time_padding: int,
                 hidden_dim: int, loss_weight: float = 1.0):
        grid = tuple(grid)
        super().__init__("visibility", sample_shape=(horizon, grid[0] * grid[1]), loss_weight=loss_weight,
                         target_key="visibility", mask_key="track_mask")
        self.grid = grid
        self.head = VisibilityHead(horizon, grid, patch, time_padding, hidden_dim)

    @classmethod
    def from_config(cls, cfg: JOPATConfig) -> VisibilityPart:
        return cls(**track_shapes(cfg), loss_weight=cfg.lambda_visibility)

    def windows(self, td, key):
        return [(key(self.target_key), self.sample_shape, _track_fields(self.sample_shape[0], self.grid))]

    def target(self, td, key, action_free):
        vis = require(td, key(self.target_key))
        check_probability(str(key(self.target_key)), vis)
        mask = optional_mask(td, key(self.mask_key), (action_free.shape[0], self.sample_shape[0]), vis.device)
        return vis.float(), mask

    def loss_terms(self, pred, target, mask):
        bce = F.binary_cross_entropy_with_logits(pred, target, reduction="none")
        out = {"loss_visibility": masked_mean(bce, mask)}
        with torch.no_grad():
            out["visibility_accuracy"] = masked_mean(((pred > 0) == target.bool()).float(), mask)
        return out


def default_parts(cfg: JOPATConfig, track_tokenizer: nn.Module | None = None) -> dict[str, ModalityPart]:
    """The parts of ``cfg.variant`` (:data:`~jopat_rl.config.VARIANT_PARTS`), built in the model's order
    (so a seed gives the same weights); ``track_tokenizer`` replaces the track patchifier."""
    if track_tokenizer is not None and not cfg.has_track:
        raise ValueError(f"track_tokenizer was given, but variant={cfg.variant!r} has no track part")
    builders = {"action": ActionPart.from_config, "latent": LatentPart.from_config,
                "track": lambda c: TrackPart.from_config(c, tokenizer=track_tokenizer),
                "visibility": VisibilityPart.from_config}
    return {name: builders[name](cfg) for name in cfg.parts}


__all__ = ["ActionPart", "LatentPart", "TrackPart", "TrackCoordinates", "VisibilityPart", "default_parts"]

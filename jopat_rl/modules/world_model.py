"""JOPATWorldModel: the encoders, the JointDiT, the heads and the DDIM sampler in one module.

The diffused variables, in the normalised units the network sees:

=============  ============================  ============================================
modality       shape                          normalisation
=============  ============================  ============================================
``action``     ``[B, K, A]``                  min/max -> [-1, 1] (:class:`Normalizer`)
``latent``     ``[B, 2, C, h, w]``            frozen target encoder (VAE scaling factor)
``track``      ``[B, H_p, N, 2]``             pixels -> ``x / image_size * 2 - 1`` (paper), or
                                             the displacement from the query point
                                             ``(x - q) / image_size * 2 * scale``
                                             (``track_coordinates="displacement"``)
=============  ============================  ============================================

plus the visibility logits ``[B, H_p, N]``, an output of the track tokens only.

Examples:
    >>> import torch
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import JOPATWorldModel
    >>> model = JOPATWorldModel(JOPATConfig.tiny())
    >>> frames = torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8)
    >>> out = model.predict(frames)
    >>> out["action"].shape, out["track"].shape, out["visibility"].shape
    (torch.Size([2, 19, 4]), torch.Size([2, 19, 100, 2]), torch.Size([2, 19, 100]))
"""

from __future__ import annotations

import os

import torch
from torch import nn

from jopat_rl.config import JOPATConfig
from jopat_rl.devices import autocast_dtype_of, check_generator, sampling_autocast
from jopat_rl.modules.ddim import DDIMSampler
from jopat_rl.modules.joint_dit import JointDiT
from jopat_rl.modules.latent_encoder import LatentHead, LatentPatchifier, make_latent_encoder
from jopat_rl.modules.normalizer import Normalizer
from jopat_rl.modules.observation_encoder import ObservationEncoder
from jopat_rl.modules.track_patchifier import TrackHead, TrackPatchifier, VisibilityHead
from jopat_rl.tracks.grid import query_grid
from jopat_rl.validation import check_finite, check_shape, check_uint8
from jopat_rl.weights import check_weights

# State-dict prefix of the frozen target encoder: its weights live in their own folder, never in checkpoints.
FROZEN_PREFIX = "target_encoder."


def make_sampler(cfg: JOPATConfig) -> DDIMSampler:
    """The config's DDIM sampler: its steps, per-modality prediction types and x0 clips."""
    return DDIMSampler(cfg.num_train_timesteps, cfg.num_inference_steps,
                       clip_sample={"action": cfg.clip_action, "track": cfg.clip_track},
                       prediction_type=cfg.prediction_type)


class JOPATWorldModel(nn.Module):
    def __init__(self, cfg: JOPATConfig):
        super().__init__()
        check_weights(cfg)  # every missing pretrained weight named at once, before any is loaded
        self.cfg = cfg
        d = cfg.hidden_dim
        self.obs_encoder = ObservationEncoder(cfg)
        self.action_norm = Normalizer(cfg.action_dim)
        if cfg.state_dim > 0:
            self.state_norm = Normalizer(cfg.state_dim)
        self.action_in = nn.Sequential(nn.Linear(cfg.action_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.action_head = nn.Linear(d, cfg.action_dim)
        nn.init.zeros_(self.action_head.weight)
        nn.init.zeros_(self.action_head.bias)
        if cfg.has_latent:
            self.target_encoder = make_latent_encoder(cfg)
            self.target_encoder.requires_grad_(False)
            self.latent_in = LatentPatchifier(cfg)
            self.latent_head = LatentHead(cfg)
        if cfg.has_track:
            self.track_in = TrackPatchifier(cfg)
            self.track_head = TrackHead(cfg)
            if cfg.track_coordinates == "displacement":
                # The data's query grid, derived from the config, so not saved in checkpoints.
                queries = query_grid(cfg.image_size, cfg.image_size, cfg.track_grid[0])
                self.register_buffer("track_queries", queries, persistent=False)
        if cfg.has_visibility:
            self.visibility_head = VisibilityHead(cfg)
        self.dit = JointDiT(cfg)
        self.sampler = make_sampler(cfg)

    # --- shapes ----------------------------------------------------------------------------
    @property
    def modalities(self) -> tuple[str, ...]:
        return self.dit.modalities

    def sample_shapes(self, batch: int) -> dict[str, tuple[int, ...]]:
        cfg = self.cfg
        shapes = {"action": (batch, cfg.action_horizon, cfg.action_dim)}
        if cfg.has_latent:
            shapes["latent"] = (batch, cfg.latent_frames, cfg.latent_channels, cfg.latent_size, cfg.latent_size)
        if cfg.has_track:
            shapes["track"] = (batch, cfg.track_horizon, cfg.num_track_points, 2)
        return shapes

    def check_fixed(self, fixed: dict[str, torch.Tensor] | None) -> dict[str, torch.Tensor]:
        fixed = dict(fixed or {})
        unknown = set(fixed) - set(self.modalities)
        if unknown:
            raise KeyError(f"cannot fix {sorted(unknown)}: this variant has modalities {self.modalities}")
        return fixed

    def initial_noise(self, cond: torch.Tensor, fixed=(), generator: torch.Generator | None = None) -> dict:
        """The Gaussian start of every modality not in ``fixed``, on ``cond``'s device, in fp32 (or
        ``cond``'s dtype if wider): the DDIM update runs in the noise's dtype, never in bf16."""
        check_generator(generator, cond.device)
        dtype = torch.promote_types(cond.dtype, torch.float32)
        return {
            m: torch.randn(s, generator=generator, device=cond.device, dtype=dtype)
            for m, s in self.sample_shapes(cond.shape[0]).items()
            if m not in fixed
        }

    # --- encoders -----------------------------------------------------------------------------
    def encode_observation(self, pixels_history, state=None, task_index=None) -> torch.Tensor:
        """``c_t`` from the uint8 frame history, the raw state and the task index."""
        if pixels_history.ndim and pixels_history.shape[0] == 0:
            raise ValueError(f"key 'pixels_history': the batch is empty (shape {list(pixels_history.shape)}); "
                             f"give at least one observation")
        if self.cfg.state_dim > 0:
            if state is None:
                raise KeyError(f"key 'state' is missing: this model has state_dim={self.cfg.state_dim}")
            check_shape("state", state, (self.cfg.state_dim,))
            state = self.state_norm.normalize(state.float())
        return self.obs_encoder(pixels_history, state, task_index)

    @torch.no_grad()
    def encode_future(self, future_pixels: torch.Tensor) -> torch.Tensor:
        """Frozen target latents ``[B, F, C, h, w]`` of ``future_pixels [B, F, 3, H, W]``."""
        cfg = self.cfg
        check_shape("future_pixels", future_pixels, (cfg.latent_frames, 3, cfg.image_size, cfg.image_size))
        check_uint8("future_pixels", future_pixels)
        b = future_pixels.shape[0]
        z = self.target_encoder(future_pixels.flatten(0, 1))
        return z.view(b, cfg.latent_frames, *z.shape[1:])

    def normalize_tracks(self, tracks_px: torch.Tensor) -> torch.Tensor:
        """Pixel tracks ``[..., H_p, N, 2]`` -> the diffused track variable (``cfg.track_coordinates``)."""
        cfg = self.cfg
        if cfg.track_coordinates == "displacement":
            return (tracks_px - self.track_queries) / cfg.image_size * (2 * cfg.track_displacement_scale)
        return tracks_px / cfg.image_size * 2 - 1

    def denormalize_tracks(self, tracks: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`normalize_tracks`: pixels."""
        cfg = self.cfg
        if cfg.track_coordinates == "displacement":
            return tracks / (2 * cfg.track_displacement_scale) * cfg.image_size + self.track_queries
        return (tracks + 1) / 2 * cfg.image_size

    # --- denoiser -------------------------------------------------------------------------------
    def denoise(
        self,
        x: dict[str, torch.Tensor],
        timesteps: dict[str, torch.Tensor],
        cond: torch.Tensor,
        keep: dict[str, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Noise predictions per modality (and ``"visibility"`` logits) for noisy inputs ``x``."""
        tokens = {"action": self.action_in(x["action"])}
        if self.cfg.has_latent:
            tokens["latent"] = self.latent_in(x["latent"])
        if self.cfg.has_track:
            tokens["track"] = self.track_in(x["track"])
        h = self.dit(tokens, cond, timesteps, keep)
        out = {"action": self.action_head(h["action"])}
        if self.cfg.has_latent:
            out["latent"] = self.latent_head(h["latent"])
        if self.cfg.has_track:
            out["track"] = self.track_head(h["track"])
        if self.cfg.has_visibility:
            out["visibility"] = self.visibility_head(h["track"])
        return out

    def sample(
        self,
        cond: torch.Tensor,
        fixed: dict[str, torch.Tensor] | None = None,
        noise: dict[str, torch.Tensor] | None = None,
        generator: torch.Generator | None = None,
        fast: bool = False,
        precision: str | None = None,
    ) -> dict[str, torch.Tensor]:
        """DDIM-sample every modality not in ``fixed`` (normalised units), conditioned on ``cond``.

        ``generator`` must be on ``cond``'s device (the model's). ``precision="bf16"`` runs the
        network under bf16 autocast (:func:`jopat_rl.devices.sampling_autocast`); the DDIM update
        stays fp32 either way.

        ``fixed={"action": a}`` gives forward dynamics: tracks and latents given actions.
        ``fast=True`` uses the eager :class:`~jopat_rl.modules.fast_sampling.FastSampler`
        (inference only: this model's own modules fed per-chunk constants, no autograd); it draws
        the same noise and agrees with this reference loop within 1e-4
        (``tests/test_fast_sampling.py``).
        """
        if fast:
            from jopat_rl.modules.fast_sampling import fast_sampler

            amp = autocast_dtype_of(precision, cond.device)
            return fast_sampler(self, autocast_dtype=amp).sample(cond, fixed=fixed, noise=noise, generator=generator)
        fixed = self.check_fixed(fixed)
        if noise is None:
            noise = self.initial_noise(cond, fixed, generator)

        def denoise(xs, ts):
            with sampling_autocast(precision, cond.device):
                return self.denoise(xs, ts, cond)

        return self.sampler.sample(denoise, noise=noise, fixed=fixed)

    @torch.no_grad()
    def predict(
        self,
        pixels_history: torch.Tensor,
        state: torch.Tensor | None = None,
        task_index: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        fixed_action: torch.Tensor | None = None,
        fast: bool = False,
        precision: str | None = None,
        noise: dict[str, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Sample in raw units: actions, tracks in pixels, latents, visibility logits.

        The inputs must be on the model's device (:class:`~jopat_rl.modules.JOPATActor` moves them).
        ``fast=True``: the optimised sampling path (see :meth:`sample`); the encoder runs once either way.
        ``precision``: ``"fp32"`` (default) or ``"bf16"`` autocast of the encoder and the network.
        ``noise``: the DDIM start per modality (:meth:`sample_shapes`) instead of drawing it from ``generator``,
        so each row can have its own noise stream (``jopat_rl.evaluation.policy_runner``: per-episode noise).
        """
        if fixed_action is not None:  # forward dynamics: NaN actions would give NaN tracks silently
            cfg = self.cfg
            check_shape("fixed_action", fixed_action, (cfg.action_horizon, cfg.action_dim))
            check_finite("fixed_action", fixed_action)
        if fast and precision not in (None, "fp32"):
            if noise is not None:
                raise ValueError("predict: noise= is not supported with fast=True and a reduced precision "
                                 "(the graphed sampler draws its own noise); use precision='fp32'")
            from jopat_rl.modules.fast_sampling import fast_sampler

            amp = autocast_dtype_of(precision, pixels_history.device)
            out = fast_sampler(self, autocast_dtype=amp).predict(pixels_history, state, task_index,
                                                                 generator=generator, fixed_action=fixed_action)
            return out
        with sampling_autocast(precision, pixels_history.device):
            cond = self.encode_observation(pixels_history, state, task_index)
        cond = cond.float() if cond.dtype in (torch.bfloat16, torch.float16) else cond
        fixed = None if fixed_action is None else {"action": self.action_norm.normalize(fixed_action)}
        out = self.sample(cond, fixed=fixed, noise=noise, generator=generator, fast=fast, precision=precision)
        out["action"] = self.action_norm.denormalize(out["action"])
        if "track" in out:
            out["track"] = self.denormalize_tracks(out["track"])
        return out

    def with_sampling(self, **changes) -> JOPATWorldModel:
        """This model with other sampling settings (``num_inference_steps``, ``clip_action``,
        ``clip_track``), sharing its weights; ``self`` when nothing changes."""
        allowed = {"num_inference_steps", "clip_action", "clip_track"}
        if set(changes) - allowed:
            raise ValueError(f"with_sampling changes only {sorted(allowed)}, got {sorted(set(changes) - allowed)}")
        if all(getattr(self.cfg, k) == v for k, v in changes.items()):
            return self
        import copy

        other = copy.copy(self)  # a shallow copy: the same submodules, parameters and buffers
        other._modules = dict(self._modules)
        other.__dict__.pop("_fast_samplers", None)  # built for the old settings
        other.cfg = self.cfg.replace(**changes)
        other.sampler = make_sampler(other.cfg).to(self.action_head.weight.device)
        return other

    # --- persistence ------------------------------------------------------------------------------
    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """Everything but the frozen target encoder, whose weights live in their own folder."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith(FROZEN_PREFIX)}

    def save(self, path: str | os.PathLike) -> None:
        """Config, weights and normalisation statistics in one ``torch.save`` file, written atomically
        (:mod:`jopat_rl.atomic`). It holds tensors and plain data only, so :meth:`load` reads it with
        ``weights_only=True``; :meth:`save_pretrained` is the format to share (safetensors + JSON)."""
        from jopat_rl.atomic import atomic_torch_save

        atomic_torch_save({"config": self.cfg.to_dict(), "state_dict": self.trainable_state_dict()}, path)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location="cpu", **config_overrides) -> JOPATWorldModel:
        """Rebuild the model from a :meth:`save` file (read with ``weights_only=True``: a file that needs
        pickle is refused, :class:`~jopat_rl.checkpoint_io.UnsafeCheckpointError`) or a
        :meth:`save_pretrained` directory; truncated or mismatched files are refused whole."""
        from jopat_rl.checkpoint_io import load_state_strictly, read_checkpoint

        if os.path.isdir(path):
            return cls.from_pretrained(path, map_location=map_location, **config_overrides)
        payload = read_checkpoint(path)
        if "config" not in payload or "state_dict" not in payload:
            raise ValueError(f"{path} is not a JOPATWorldModel.save file (keys {sorted(payload)[:6]})")
        cfg = JOPATConfig.from_dict({**payload["config"], **config_overrides}, legacy=True)
        model = cls(cfg)
        load_state_strictly(model, payload["state_dict"], f"checkpoint {path}", ignore_prefix=FROZEN_PREFIX)
        return model.to(map_location) if map_location not in (None, "cpu") else model

    def save_pretrained(self, directory: str | os.PathLike) -> None:
        """Write ``directory`` with ``config.json`` (the full config, and the frozen encoders' identity and
        checksum) and ``model.safetensors`` (trainable weights and normaliser statistics); nothing pickled,
        the frozen target encoder not copied, the folder published atomically (:mod:`jopat_rl.pretrained`)."""
        from jopat_rl.pretrained import write_pretrained

        write_pretrained(self, directory, self.trainable_state_dict())

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, map_location="cpu", **config_overrides) -> JOPATWorldModel:
        """The model of a :meth:`save_pretrained` directory. ``config_overrides`` replace saved fields (e.g.
        ``latent_encoder_path`` where the frozen encoder lives on this machine); a frozen encoder whose
        checksum differs from the recorded one, a truncated or changed weights file, or weights that do not
        match the config are refused before anything is loaded."""
        from jopat_rl.checkpoint_io import load_state_strictly
        from jopat_rl.pretrained import check_frozen, read_pretrained

        saved = read_pretrained(directory)
        cfg = JOPATConfig.from_dict({**saved["config"], **config_overrides}, legacy=True)
        model = cls(cfg)
        check_frozen(saved["frozen"], model, f"from_pretrained({str(directory)!r})")
        load_state_strictly(model, saved["state_dict"], f"model directory {directory}", ignore_prefix=FROZEN_PREFIX)
        return model.to(map_location) if map_location not in (None, "cpu") else model

__all__ = ["JOPATWorldModel", "FROZEN_PREFIX"]

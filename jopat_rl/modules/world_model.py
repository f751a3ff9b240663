"""JOPATWorldModel: the encoders, the modality parts, the JointDiT and the DDIM sampler in one module.

The model holds its parts by name (:attr:`JOPATWorldModel.parts`, :mod:`jopat_rl.modules.parts`):
each diffused part (``action``, ``latent``, ``track``) tokenises its variable, decodes its
prediction and maps raw units to the diffused variable and back; output parts (``visibility``)
decode another part's tokens. ``JOPATWorldModel(cfg)`` builds the parts of ``cfg.variant``;
``parts={...}`` gives others (a new modality defined outside the package), ``track_tokenizer=``
swaps the track patchifier and ``obs_encoder=`` the conditioning encoder.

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
from collections.abc import Mapping
from types import MappingProxyType

import torch
from torch import nn

from jopat_rl.config import JOPATConfig
from jopat_rl.devices import autocast_dtype_of, check_generator, sampling_autocast
from jopat_rl.modules.ddim import DDIMSampler
from jopat_rl.modules.joint_dit import JointDiT
from jopat_rl.modules.modality import ModalityPart
from jopat_rl.modules.normalizer import Normalizer
from jopat_rl.modules.observation_encoder import ObservationEncoder
from jopat_rl.modules.parts import default_parts
from jopat_rl.pretrained_weights import check_weights
from jopat_rl.validation import check_finite, check_shape

# State-dict prefix of the frozen target encoder: its weights live in their own folder, never in checkpoints.
FROZEN_PREFIX = "target_encoder."


def make_sampler(cfg: JOPATConfig, parts: Mapping[str, ModalityPart] | None = None) -> DDIMSampler:
    """The config's DDIM sampler: its steps, per-modality prediction types and x0 clips (the config's for
    actions and tracks, and each part's own ``clip`` where it sets one)."""
    clips = {"action": cfg.clip_action, "track": cfg.clip_track}
    clips.update({n: p.clip for n, p in (parts or {}).items() if p.clip is not None})
    return DDIMSampler(cfg.num_train_timesteps, cfg.num_inference_steps, clip_sample=clips,
                       prediction_type=cfg.prediction_type)


def _check_parts(parts: Mapping[str, ModalityPart]) -> None:
    if "action" not in parts or not parts["action"].diffused:
        raise ValueError(f"parts must hold a diffused 'action' part (the policy's output), got {list(parts)}")
    for name, part in parts.items():
        if not isinstance(part, ModalityPart) or part.name != name:
            raise TypeError(f"parts[{name!r}] must be a ModalityPart named {name!r}, got {part!r}")
        if part.source is not None and part.source not in parts:
            raise ValueError(f"part {name!r} decodes the tokens of {part.source!r}, which is not among {list(parts)}")
        own = [n for n, _ in part.named_parameters(recurse=False)] + [n for n, _ in part.named_buffers(recurse=False)]
        if own:
            raise ValueError(f"part {name!r} holds {own} directly: hold parameters and buffers in a child module, "
                             f"which the model registers (ModalityPart.registered_modules)")


class JOPATWorldModel(nn.Module):
    """The JOPAT world-action model.

    Args:
        cfg: the model's :class:`~jopat_rl.JOPATConfig` (shapes, sampler, encoders).
        parts: ``{name: ModalityPart}`` in sequence order; None: the parts of ``cfg.variant``
            (:func:`~jopat_rl.modules.parts.default_parts`). Must hold an ``"action"`` part.
        track_tokenizer: replaces the track patchifier of the default parts (``tracks [B, H_p, N, 2] ->
            tokens [B, L_p, D]`` with the patchifier's token count, which the track head decodes).
        obs_encoder: replaces the config's :class:`ObservationEncoder` (``pixels, state, task -> [B, D]``).
    """

    def __init__(self, cfg: JOPATConfig, parts: Mapping[str, ModalityPart] | None = None, *,
                 track_tokenizer: nn.Module | None = None, obs_encoder: nn.Module | None = None):
        super().__init__()
        if parts is not None and track_tokenizer is not None:
            raise ValueError("give track_tokenizer= or parts=, not both (build the track part with the tokenizer)")
        check_weights(cfg)  # every missing pretrained weight named at once, before any is loaded
        self.cfg = cfg
        self.obs_encoder = ObservationEncoder(cfg) if obs_encoder is None else obs_encoder
        if cfg.state_dim > 0:
            self.state_norm = Normalizer(cfg.state_dim)
        # built after the encoder and before the DiT, as the seeds' initial weights assume
        parts = default_parts(cfg, track_tokenizer) if parts is None else dict(parts)
        _check_parts(parts)
        for part in parts.values():
            for name, module in part.registered_modules().items():
                if name in self._modules or hasattr(self, name):
                    raise ValueError(f"part {part.name!r}: the model already has a {name!r}")
                self.add_module(name, module)
        self._parts = parts  # not a child: its modules are registered above under their state-dict names
        counts = {n: p.num_tokens for n, p in parts.items() if p.diffused}
        self.dit = JointDiT.from_config(cfg, {**counts, "register": cfg.num_registers})
        self.sampler = make_sampler(cfg, parts)

    # --- parts and shapes ------------------------------------------------------------------
    @property
    def parts(self) -> Mapping[str, ModalityPart]:
        """The parts by name, in sequence order (read-only)."""
        return MappingProxyType(self._parts)

    @property
    def modalities(self) -> tuple[str, ...]:
        """The diffused parts, in sequence order."""
        return self.dit.modalities

    def sample_shapes(self, batch: int) -> dict[str, tuple[int, ...]]:
        return {m: (batch, *self._parts[m].sample_shape) for m in self.modalities}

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

    def encode_future(self, future_pixels: torch.Tensor) -> torch.Tensor:
        """Frozen target latents ``[B, F, C, h, w]`` of ``future_pixels [B, F, 3, H, W]`` (the latent part's)."""
        return self._parts["latent"].encode(future_pixels)

    def normalize_tracks(self, tracks_px: torch.Tensor) -> torch.Tensor:
        """Pixel tracks ``[..., H_p, N, 2]`` -> the diffused track variable (``cfg.track_coordinates``)."""
        return self._parts["track"].normalize(tracks_px)

    def denormalize_tracks(self, tracks: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`normalize_tracks`: pixels."""
        return self._parts["track"].denormalize(tracks)

    # --- denoiser -------------------------------------------------------------------------------
    def denoise(
        self,
        x: dict[str, torch.Tensor],
        timesteps: dict[str, torch.Tensor],
        cond: torch.Tensor,
        keep: dict[str, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Predictions per diffused part, and each output part's (``"visibility"`` logits), for noisy inputs ``x``."""
        parts = self._parts
        h = self.dit({m: parts[m].tokenize(x[m]) for m in self.modalities}, cond, timesteps, keep)
        return {n: p.decode(h[n] if p.diffused else h[p.source]) for n, p in parts.items()}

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
            check_shape("fixed_action", fixed_action, self._parts["action"].sample_shape)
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
        fixed = None if fixed_action is None else {"action": self._parts["action"].normalize(fixed_action)}
        out = self.sample(cond, fixed=fixed, noise=noise, generator=generator, fast=fast, precision=precision)
        return self.to_raw(out)

    def to_raw(self, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``out`` with each diffused part's sample in raw units (actions, track pixels), in place."""
        for m in self.modalities:
            if m in out:
                out[m] = self._parts[m].denormalize(out[m])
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
        other.sampler = make_sampler(other.cfg, self._parts).to(self.action_head.weight.device)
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
        cfg = _saved_config(payload["config"], config_overrides, f"checkpoint {path}")
        check_saved_shapes(cfg, payload["state_dict"], f"checkpoint {path}")
        model = cls(cfg)
        load_state_strictly(model, payload["state_dict"], f"checkpoint {path}", ignore_prefix=FROZEN_PREFIX)
        return model.to(map_location) if map_location not in (None, "cpu") else model

    def save_pretrained(self, directory: str | os.PathLike) -> None:
        """Write ``directory`` with ``config.json`` (the full config, and the frozen encoders' identity and
        checksum) and ``model.safetensors`` (trainable weights and normaliser statistics); nothing pickled,
        the frozen target encoder not copied, the folder published atomically (:mod:`jopat_rl.model_directory`)."""
        from jopat_rl.model_directory import write_pretrained

        write_pretrained(self, directory, self.trainable_state_dict())

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, map_location="cpu", **config_overrides) -> JOPATWorldModel:
        """The model of a :meth:`save_pretrained` directory. ``config_overrides`` replace saved fields (e.g.
        ``latent_encoder_path`` where the frozen encoder lives on this machine); a frozen encoder whose
        checksum differs from the recorded one, a truncated or changed weights file, or weights that do not
        match the config are refused before anything is loaded."""
        from jopat_rl.checkpoint_io import load_state_strictly
        from jopat_rl.model_directory import check_frozen, read_pretrained

        saved = read_pretrained(directory)
        cfg = _saved_config(saved["config"], config_overrides, f"{directory}/config.json")
        check_saved_shapes(cfg, saved["state_dict"], f"model directory {directory}")
        model = cls(cfg)
        check_frozen(saved["frozen"], model, f"from_pretrained({str(directory)!r})")
        load_state_strictly(model, saved["state_dict"], f"model directory {directory}", ignore_prefix=FROZEN_PREFIX)
        return model.to(map_location) if map_location not in (None, "cpu") else model


def _saved_config(saved: dict, overrides: dict, where: str) -> JOPATConfig:
    """The saved config with ``overrides``; a field no model can have is refused naming the file."""
    try:
        return JOPATConfig.from_dict({**saved, **overrides})
    except ValueError as err:
        given = f" with overrides {sorted(overrides)}" if overrides else ""
        raise ValueError(f"{where}{given}: {err}\nNothing was loaded") from None


def check_saved_shapes(cfg: JOPATConfig, state: dict, where: str) -> None:
    """Refuse ``state`` (saved weights) unless its keys and shapes are the ones ``cfg`` builds, before the
    model is built: a ``config.json`` edited to ``depth=1e5`` must not allocate the model it describes. The
    shapes come from building ``cfg`` under :class:`~torch._subclasses.fake_tensor.FakeTensorMode`
    (tensors without storage), with weight-free stand-ins for the frozen encoders, whose files hold no
    trainable shape; a text encoder's table depends on its folder and is compared after the real build."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from jopat_rl.checkpoint_io import check_state_matches

    text = cfg.task_conditioning == "text"
    stand_in = cfg.replace(latent_encoder="pooled_pixels", latent_encoder_path=None, encoder_weights=None,
                           **({"task_conditioning": "embedding", "text_encoder_path": None} if text else {}))
    with FakeTensorMode():
        shapes = {k: v.shape for k, v in JOPATWorldModel(stand_in).state_dict().items()}
    own = {k: torch.empty(s, device="meta") for k, s in shapes.items()}
    kept = lambda k: not k.startswith(FROZEN_PREFIX) and not (text and "task_encoder." in k)  # noqa: E731
    check_state_matches(own, state, f"{where}: the saved config vs its weights", kept)


__all__ = ["JOPATWorldModel", "FROZEN_PREFIX", "check_saved_shapes"]

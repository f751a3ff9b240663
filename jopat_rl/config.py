"""One dataclass holding every JOPAT model hyperparameter, with the paper's values as defaults.

The ``paper`` preset is the paper's model: the model rows of the paper's hyperparameter table
(appendix, ``tab:hyperparams``) with its pretrained encoders (SDXL VAE, ImageNet ResNet-18), loaded
from local files (:mod:`jopat_rl.pretrained_weights`). ``paper_architecture`` has the same shapes with
weight-free stand-in encoders, for tests and CPU benchmarks. ``tiny`` keeps every structural choice but shrinks the sizes so the
whole model trains on 2 CPU cores. Validation in ``__post_init__`` explains each violated
constraint instead of letting a shape error surface deep inside the model.

The config is the one source of truth for shapes: the data windows are derived from it with
:meth:`jopat_rl.data.windows.WindowSpec.from_config`, and :class:`~jopat_rl.objectives.JOPATLoss`
refuses a batch whose windows disagree with it. Optimisation settings (learning rate, weight
decay, betas, batch size, LR schedule, warmup) are not model settings: they live in
:class:`jopat_rl.training.TrainConfig`, whose ``paper_pretrain()`` / ``paper_finetune()`` presets
hold the paper's values.

Examples:
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.data.windows import WindowSpec
    >>> cfg = JOPATConfig.paper_architecture()  # paper(): the same, with the pretrained encoders
    >>> cfg.num_tokens
    {'action': 19, 'latent': 196, 'track': 250, 'register': 8}
    >>> JOPATConfig.tiny(variant="action_only").has_track
    False
    >>> spec = WindowSpec.from_config(JOPATConfig.tiny(future_offset=8))
    >>> spec.future_offset, spec.action_horizon, spec.track_horizon
    (8, 19, 19)
"""

from __future__ import annotations

import dataclasses
import math
import unicodedata
from dataclasses import dataclass

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")  # diffusers' names
DIFFUSED = ("action", "latent", "track")
TRACK_COORDINATES = ("absolute", "displacement")
# The named presets of the model's parts: variant name -> the modalities it diffuses ("action",
# "latent", "track") and the outputs it predicts ("visibility", read from the track tokens). The
# parts themselves are built by jopat_rl.modules.parts.default_parts, in this order.
VARIANT_PARTS = {
    "joint": ("action", "latent", "track", "visibility"),
    "latent_only": ("action", "latent"),
    "track_only": ("action", "track", "visibility"),
    "no_visibility": ("action", "latent", "track"),
    "action_only": ("action",),
    "track_no_visibility": ("action", "track"),
}
VARIANTS = tuple(VARIANT_PARTS)
TASK_CONDITIONING = ("none", "embedding", "text")
LATENT_ENCODERS = ("pooled_pixels", "sdxl_vae")
ENCODER_BACKBONES = ("resnet18", "cnn")

# The smallest valid value of each integer field that has one (the others are checked against
# each other in JOPATConfig._problems).
_AT_LEAST = {
    "image_size": 1, "obs_history": 1, "future_offset": 0, "action_horizon": 1, "track_horizon": 1,
    "executed_prefix": 1, "action_dim": 1, "state_dim": 0, "latent_channels": 1, "latent_frames": 1,
    "latent_downsample": 1, "track_time_padding": 0, "depth": 1, "hidden_dim": 1, "num_heads": 1,
    "num_registers": 0, "num_train_timesteps": 1, "num_inference_steps": 1,
}
# The largest value of each size no JOPAT model can usefully exceed (the paper's in brackets). A
# config.json or override beyond them would allocate terabytes before a weight is compared, so they
# are refused first; the weights' shapes are then checked against the config before it is built.
_AT_MOST = {
    "image_size": 4096, "obs_history": 64, "future_offset": 10_000, "action_horizon": 4096,  # 224, 2, 16, 19
    "track_horizon": 4096, "executed_prefix": 4096, "action_dim": 4096, "state_dim": 4096,  # 19, 8, 7, 0
    "num_views": 64, "latent_channels": 1024, "latent_frames": 1024, "latent_downsample": 1024,  # 1, 4, 2, 8
    "track_time_padding": 1024, "depth": 256, "hidden_dim": 16384, "num_heads": 1024,  # 1, 12, 768, 12
    "num_registers": 4096, "num_train_timesteps": 100_000, "num_inference_steps": 100_000,  # 8, 100, 10
    "mlp_ratio": 64, "track_displacement_scale": 1e6,  # 4, 4
}
_TUPLE_AT_MOST = 1024  # each entry of latent_patch, track_grid (25x25 in the paper), track_patch
_MAX_TASKS = 100_000


@dataclass
class JOPATConfig:
    # --- data and representation -------------------------------------------------------
    image_size: int = 224
    obs_history: int = 2  # RGB frames o_{t-1:t} fed to the conditioning encoder
    future_offset: int = 16  # H: the future window is o_{t+H:t+H+1}
    action_horizon: int = 19  # K
    track_horizon: int = 19  # H_p
    executed_prefix: int = 8  # actions executed before replanning
    action_dim: int = 7
    state_dim: int = 0  # 0 disables the proprioceptive input (the paper uses none)
    # Cameras fed to the conditioning encoder (the paper: 1). With V > 1, pixels_history is
    # [B, T, V, 3, H, W] (view 0 first); the future latents and the tracks come from view 0 only.
    num_views: int = 1
    latent_channels: int = 4
    latent_frames: int = 2
    latent_downsample: int = 8  # SDXL VAE: 224x224 -> 28x28
    latent_patch: tuple[int, int, int] = (2, 2, 2)  # (time, h, w) of the latent Conv3d patchifier
    track_grid: tuple[int, int] = (25, 25)  # query points H_g x W_g, N = H_g * W_g
    track_patch: tuple[int, int, int] = (2, 5, 5)  # (time, grid_h, grid_w)
    # H_p=19 is odd while the time patch is 2: the last track step is replicated this many
    # times before patchifying and the copies are dropped again at the head (docs/architecture.md).
    track_time_padding: int = 1

    # --- model ---------------------------------------------------------------------------
    # "resnet18" (paper, torchvision) or "cnn", a 4-layer GroupNorm CNN that the tiny preset
    # uses because ResNet-18 backward dominates a CPU training step (docs/performance.md).
    encoder_backbone: str = "resnet18"
    # Local file with torchvision's ResNet-18 ImageNet state_dict (resnet18-f37072fd.pth); None: random init.
    encoder_weights: str | None = None
    # "pooled_pixels" (weight-free stand-in) or "sdxl_vae" (the paper's; needs latent_encoder_path).
    # The field defaults are the stand-ins; paper() sets the paper's (jopat_rl/pretrained_weights.py).
    latent_encoder: str = "pooled_pixels"
    latent_encoder_path: str | None = None  # local diffusers folder of the SDXL VAE
    depth: int = 12
    hidden_dim: int = 768
    num_heads: int = 12
    mlp_ratio: float = 4.0
    num_registers: int = 8
    dropout: float = 0.0
    variant: str = "joint"

    # --- task conditioning -----------------------------------------------------------------
    task_conditioning: str = "none"  # "embedding": learned per task string; "text": frozen text encoder
    task_names: tuple[str, ...] = ()
    text_encoder_path: str | None = None  # local Hugging Face folder (task_conditioning="text")

    # --- diffusion -------------------------------------------------------------------------
    beta_schedule: str = "squaredcos_cap_v2"
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    # What the denoiser predicts, as diffusers names it: "epsilon" (the paper), "sample" (x0) or
    # "v_prediction"; one name for every modality, or a mapping such as {"track": "sample"} (the
    # modalities it omits predict epsilon). docs/results.md has the measurements behind tiny()'s.
    prediction_type: str | dict = "epsilon"
    clip_action: float | None = 1.0  # actions live in [-1, 1] after normalisation
    # x0 clamp of the diffused track variable at sampling time (None: none, as the paper states).
    # Out-of-frame points are valid targets, so the range must exceed the frame's [-1, 1].
    clip_track: float | None = None

    # --- track parametrisation ---------------------------------------------------------------
    # "absolute" (paper): the diffused variable is x / image_size * 2 - 1. "displacement": it is
    # the motion from the query point, (x - q) / image_size * 2 * track_displacement_scale, so the
    # no-motion track (most points of a manipulation video) is the zero of the variable and a
    # move of image_size / (2 * scale) pixels is 1.
    track_coordinates: str = "absolute"
    track_displacement_scale: float = 4.0

    # --- loss weights (read by JOPATLoss; optimisation settings live in TrainConfig) ----------
    lambda_action: float = 1.0
    lambda_latent: float = 1.0
    lambda_track: float = 1.0
    lambda_visibility: float = 1.0

    # ---------------------------------------------------------------------------------------
    @classmethod
    def paper(cls, **overrides) -> JOPATConfig:
        """The paper's model: the model rows of the paper's hyperparameter table with its pretrained
        encoders, the frozen SDXL VAE latent target and the ImageNet ResNet-18 (optimisation:
        ``TrainConfig.paper_*``).

        The weights load from local paths: ``latent_encoder_path`` (a diffusers folder) and
        ``encoder_weights`` (torchvision's ``resnet18-f37072fd.pth``). Those not given (or given as
        None) default to the weights directory, ``$JOPAT_WEIGHTS`` or ``~/.cache/jopat_rl/weights``
        (:mod:`jopat_rl.pretrained_weights`; ``python -m jopat_rl.pretrained_weights`` fetches them there). A missing or
        malformed weight raises :class:`~jopat_rl.pretrained_weights.MissingWeightsError` here, naming each one
        with its layout and source, so a run stops before any data work. Weight-free stand-ins:
        :meth:`paper_architecture`.
        """
        from jopat_rl.pretrained_weights import check_weights, default_paths

        paths = {k: v for k, v in default_paths().items() if overrides.get(k) is None}
        if overrides.get("encoder_backbone", "resnet18") != "resnet18":
            paths.pop("encoder_weights")  # the ImageNet file is ResNet-18's only
        cfg = cls(**{"latent_encoder": "sdxl_vae", **overrides, **paths})
        check_weights(cfg)
        return cfg

    @classmethod
    def paper_architecture(cls, **overrides) -> JOPATConfig:
        """The paper's shapes and settings with weight-free stand-in encoders (pooled-pixel latent
        target, randomly initialised ResNet-18): for tests and CPU benchmarks, never for results
        reported as the paper's. Every table that used it says so. Needs no file."""
        return cls(**{"latent_encoder": "pooled_pixels", "encoder_weights": None, **overrides})

    @classmethod
    def tiny(cls, **overrides) -> JOPATConfig:
        """Same structure, small enough to train on 2 CPU cores (64x64 frames, 10x10 query grid), with
        the track parametrisation that samples right at this scale (displacements, x0 prediction)."""
        base = dict(
            image_size=64,
            action_dim=4,
            encoder_backbone="cnn",
            track_grid=(10, 10),
            depth=4,
            hidden_dim=128,
            num_heads=4,
            num_registers=4,
            # Tracks as displacements from their query points, predicted as x0 ("sample"): at this
            # scale the paper's epsilon prediction of absolute coordinates samples tracks worse than
            # holding the points still (docs/results.md).
            prediction_type={"track": "sample"},
            track_coordinates="displacement",
            clip_track=8.0,
        )
        base.update(overrides)
        return cls(**base)

    def replace(self, **changes) -> JOPATConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> JOPATConfig:
        """A config from ``to_dict()`` output (e.g. a checkpoint's ``config``); an unknown field is refused."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"JOPATConfig got unknown fields {sorted(unknown)}")
        tuples = {f.name for f in dataclasses.fields(cls) if "tuple" in str(f.type)}
        return cls(**{k: tuple(v) if k in tuples and v is not None else v for k, v in d.items()})

    # --- derived ---------------------------------------------------------------------------
    @property
    def parts(self) -> tuple[str, ...]:
        """The names of the variant's parts (:data:`VARIANT_PARTS`), in model order."""
        return VARIANT_PARTS.get(self.variant, ())

    @property
    def has_latent(self) -> bool:
        return "latent" in self.parts

    @property
    def has_track(self) -> bool:
        return "track" in self.parts

    @property
    def has_visibility(self) -> bool:
        return "visibility" in self.parts

    @property
    def latent_size(self) -> int:
        return self.image_size // self.latent_downsample

    @property
    def pixels_history_shape(self) -> tuple[int, ...]:
        """Per-sample shape of ``pixels_history``: ``(T, 3, H, W)`` for one view (the paper's layout),
        ``(T, V, 3, H, W)`` for ``num_views = V > 1``."""
        s = self.image_size
        views = (self.num_views,) if self.num_views > 1 else ()
        return (self.obs_history, *views, 3, s, s)

    @property
    def num_track_points(self) -> int:
        return self.track_grid[0] * self.track_grid[1]

    @property
    def padded_track_horizon(self) -> int:
        return self.track_horizon + self.track_time_padding

    @property
    def num_tokens(self) -> dict[str, int]:
        lt, lh, lw = self.latent_patch
        pt, ph, pw = self.track_patch
        s = self.latent_size
        latent = (self.latent_frames // lt) * (s // lh) * (s // lw) if self.has_latent else 0
        track = (
            (self.padded_track_horizon // pt) * (self.track_grid[0] // ph) * (self.track_grid[1] // pw)
            if self.has_track
            else 0
        )
        return {"action": self.action_horizon, "latent": latent, "track": track, "register": self.num_registers}

    @property
    def sequence_length(self) -> int:
        return sum(self.num_tokens.values())

    def prediction_type_of(self, modality: str) -> str:
        """What the denoiser predicts for ``modality`` (``"action"``, ``"latent"`` or ``"track"``)."""
        if isinstance(self.prediction_type, str):
            return self.prediction_type
        return self.prediction_type.get(modality, "epsilon")

    # --- validation --------------------------------------------------------------------------
    def _prediction_type_problems(self):
        p = self.prediction_type
        if isinstance(p, str):
            if p not in PREDICTION_TYPES:
                yield f"prediction_type={p!r} is not one of {PREDICTION_TYPES} (or a mapping modality -> one of them)"
            return
        if not isinstance(p, dict):
            yield f"prediction_type={p!r} must be one of {PREDICTION_TYPES} or a mapping {{modality: type}}"
            return
        for m, name in p.items():
            if m not in DIFFUSED:
                yield f"prediction_type[{m!r}]: the diffused modalities are {DIFFUSED}"
            elif name not in PREDICTION_TYPES:
                yield f"prediction_type[{m!r}]={name!r} is not one of {PREDICTION_TYPES}"

    def __post_init__(self):
        # YAML / JSON give lists; the config is hashable and comparable with tuples.
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                object.__setattr__(self, f.name, tuple(v))
            elif isinstance(v, dict):  # a mapping from YAML / JSON: a plain dict, compared by value
                object.__setattr__(self, f.name, dict(v))
        errors = list(self._problems())
        if errors:
            raise ValueError("Invalid JOPATConfig:\n  - " + "\n  - ".join(errors))

    def _type_and_range_problems(self):
        """Types and ranges of single fields: checked first, since the derived checks of
        :meth:`_problems` divide by and index into these values."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type == "int" and (isinstance(v, bool) or not isinstance(v, int)):
                yield f"{f.name}={v!r} must be an integer"
            elif f.type == "float" and (isinstance(v, bool) or not isinstance(v, (int, float))):
                yield f"{f.name}={v!r} must be a number"
            elif f.type == "float" and not math.isfinite(v):
                yield f"{f.name}={v!r} must be a finite number"
            elif f.type.startswith("tuple[int"):
                n = f.type.count("int")
                if (not isinstance(v, tuple) or len(v) != n
                        or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in v)):
                    yield f"{f.name}={v!r} must be {n} positive integers, e.g. {f.default!r}"
                elif max(v) > _TUPLE_AT_MOST:
                    yield f"{f.name}={v!r} must be at most {_TUPLE_AT_MOST} each (no JOPAT model is that large)"
            elif f.name in _AT_LEAST and v < _AT_LEAST[f.name]:
                yield f"{f.name}={v!r} must be >= {_AT_LEAST[f.name]}"
            if f.name in _AT_MOST and isinstance(v, (int, float)) and not isinstance(v, bool) and v > _AT_MOST[f.name]:
                yield f"{f.name}={v!r} must be <= {_AT_MOST[f.name]} (no JOPAT model is that large)"
        yield from self._task_name_problems()
        if isinstance(self.mlp_ratio, (int, float)) and not self.mlp_ratio > 0:
            yield f"mlp_ratio={self.mlp_ratio!r} must be > 0"
        if isinstance(self.dropout, (int, float)) and not 0 <= self.dropout < 1:
            yield f"dropout={self.dropout!r} must lie in [0, 1)"

    def _task_name_problems(self):
        """Task names are looked up as strings (:func:`~jopat_rl.modules.task_encoder.task_index_of`
        compares them in Unicode NFC), so one string, an empty name or two names equal in NFC are refused."""
        names = self.task_names
        if not isinstance(names, tuple) or not all(isinstance(n, str) for n in names):
            yield f"task_names={names!r} must be a list of task strings (one string is not a list of tasks)"
            return
        if len(names) > _MAX_TASKS:
            yield f"task_names has {len(names)} entries; at most {_MAX_TASKS}"
        if any(not n.strip() for n in names):
            yield f"task_names={names!r} holds an empty name"
        seen = [unicodedata.normalize("NFC", n) for n in names]
        dup = sorted({n for n in seen if seen.count(n) > 1})
        if dup:
            yield f"task_names holds {dup} more than once (compared in Unicode NFC); each task must be named once"

    def _problems(self):
        basic = list(self._type_and_range_problems())
        if basic:
            yield from basic
            return
        yield from self._choice_problems()
        yield from self._setting_problems()
        yield from self._patch_problems()

    def _choice_problems(self):
        """Named choices and the files they need."""
        if self.variant not in VARIANTS:
            yield f"variant={self.variant!r} is not one of {VARIANTS}"
        if self.task_conditioning not in TASK_CONDITIONING:
            yield f"task_conditioning={self.task_conditioning!r} is not one of {TASK_CONDITIONING}"
        if self.encoder_backbone not in ENCODER_BACKBONES:
            yield f"encoder_backbone={self.encoder_backbone!r} is not one of {ENCODER_BACKBONES}"
        if self.encoder_weights and self.encoder_backbone != "resnet18":
            yield "encoder_weights are ResNet-18 ImageNet weights: set encoder_backbone='resnet18'"
        if self.latent_encoder not in LATENT_ENCODERS:
            yield f"latent_encoder={self.latent_encoder!r} is not one of {LATENT_ENCODERS}"
        if self.latent_encoder == "sdxl_vae" and not self.latent_encoder_path:
            yield "latent_encoder='sdxl_vae' needs latent_encoder_path, a local diffusers AutoencoderKL folder"
        if self.task_conditioning != "none" and not self.task_names:
            yield f"task_conditioning={self.task_conditioning!r} needs task_names, the list of task strings"
        if self.task_conditioning == "text" and not self.text_encoder_path:
            yield "task_conditioning='text' needs text_encoder_path, a local Hugging Face model folder"
        if self.beta_schedule != "squaredcos_cap_v2":
            yield f"beta_schedule={self.beta_schedule!r}: only 'squaredcos_cap_v2' is implemented"
        yield from self._prediction_type_problems()

    def _setting_problems(self):
        """Settings checked against each other (single-field ranges: :meth:`_type_and_range_problems`)."""
        if self.track_coordinates not in TRACK_COORDINATES:
            yield f"track_coordinates={self.track_coordinates!r} is not one of {TRACK_COORDINATES}"
        elif self.track_coordinates == "displacement" and self.track_grid[0] != self.track_grid[1]:
            yield (f"track_coordinates='displacement' needs a square track_grid (the query grid of "
                   f"jopat_rl.tracks.grid.query_grid), got {self.track_grid}")
        if not self.track_displacement_scale > 0:
            yield f"track_displacement_scale={self.track_displacement_scale} must be > 0"
        for name in ("clip_action", "clip_track"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < math.inf):
                yield f"{name}={v!r} must be a positive finite number or None"
        if isinstance(self.num_views, int) and self.num_views < 1:
            yield f"num_views={self.num_views} must be at least 1 (the number of cameras the encoder sees)"
        if self.hidden_dim % self.num_heads:
            yield f"hidden_dim={self.hidden_dim} is not divisible by num_heads={self.num_heads}"
        elif (self.hidden_dim // self.num_heads) % 2:
            yield f"head dim {self.hidden_dim // self.num_heads} must be even"
        if not 1 <= self.executed_prefix <= self.action_horizon:
            yield f"executed_prefix={self.executed_prefix} must lie in [1, action_horizon={self.action_horizon}]"
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            yield (
                f"num_inference_steps={self.num_inference_steps} must lie in "
                f"[1, num_train_timesteps={self.num_train_timesteps}]"
            )
        if self.image_size % self.latent_downsample:
            yield (
                f"image_size={self.image_size} is not divisible by the latent downsampling "
                f"{self.latent_downsample} (SDXL VAE: 224 -> 28)"
            )
        for name in ("lambda_action", "lambda_latent", "lambda_track", "lambda_visibility"):
            if getattr(self, name) < 0:
                yield f"{name}={getattr(self, name)} must be >= 0"

    def _patch_problems(self):
        """The latent and track windows must tile into whole patches."""
        if self.has_latent:
            lt, lh, lw = self.latent_patch
            s = self.latent_size
            if self.latent_frames % lt:
                yield f"latent_frames={self.latent_frames} is not divisible by the latent time patch {lt}"
            if s % lh or s % lw:
                yield f"latent size {s}x{s} is not divisible by the latent patch ({lh}, {lw})"
        if self.has_track:
            pt, ph, pw = self.track_patch
            gh, gw = self.track_grid
            if gh % ph or gw % pw:
                yield f"track_grid={self.track_grid} is not divisible by the track patch grid size ({ph}, {pw})"
            if self.padded_track_horizon % pt:
                need = math.ceil(self.track_horizon / pt) * pt - self.track_horizon
                yield (
                    f"track_horizon={self.track_horizon} + track_time_padding={self.track_time_padding} = "
                    f"{self.padded_track_horizon} cannot be tiled by the time patch {pt}; "
                    f"use track_time_padding={need}"
                )
            elif self.track_time_padding >= pt:
                yield f"track_time_padding={self.track_time_padding} must be smaller than the time patch {pt}"


__all__ = ["JOPATConfig", "VARIANTS", "VARIANT_PARTS", "PREDICTION_TYPES", "TRACK_COORDINATES"]

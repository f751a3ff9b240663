"""``JOPATLeRobotConfig``: LeRobot's ``--policy.type=jopat``, a thin shell over the project's :class:`~jopat_rl.JOPATConfig`.

LeRobot's CLI (draccus) parses a ``PreTrainedConfig`` subclass; JOPAT's shapes and settings live in
:class:`jopat_rl.JOPATConfig`. So that there is one source of truth, this config holds no copy of
those fields: it names a ``JOPATConfig`` preset (``tiny``, ``paper``, ``paper_architecture``) and
a mapping of field overrides, and :meth:`JOPATLeRobotConfig.jopat_config` builds the ``JOPATConfig`` from
them, taking ``action_dim``, ``state_dim`` and ``num_views`` from the LeRobot features (the
dataset's at training time, the saved ``config.json``'s afterwards). Bad overrides fail here, with
``JOPATConfig``'s own messages. What is LeRobot's alone lives here: the feature mapping, the camera
order, the optimiser preset (``TrainConfig.paper_finetune``'s AdamW values) and ``use_state``.

Windows come from ``delta_timestamps``: :attr:`observation_delta_indices` fetches the frames
``t-1 .. t + max(H + 1, H_p)`` of the tracked camera (history, track clip and future frames), the
other cameras' history and the current state only (:meth:`JOPATLeRobotConfig.delta_timestamps`, which
the plugin puts behind LeRobot's ``resolve_delta_timestamps`` for this policy type), and
:attr:`action_delta_indices` the chunk ``a_{t:t+K-1}``; LeRobot's ``*_is_pad`` flags become
JOPAT's masks (:mod:`jopat_rl.lerobot.modeling_jopat`).

Example (``-m`` flags as on the command line, here through draccus directly)::

    >>> import draccus
    >>> from jopat_rl.lerobot.configuration_jopat import JOPATLeRobotConfig
    >>> cfg = draccus.parse(JOPATLeRobotConfig, args=["--preset=tiny", '--overrides={"depth": 1}', "--device=cpu"])
    >>> jc = cfg.jopat_config(action_dim=4)
    >>> jc.depth, jc.image_size, jc.action_horizon
    (1, 64, 19)
    >>> cfg.observation_delta_indices[:3], len(cfg.observation_delta_indices), cfg.action_delta_indices[-1]
    ([-1, 0, 1], 21, 18)
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamWConfig
from lerobot.utils.constants import ACTION, OBS_PREFIX, OBS_STATE

from jopat_rl.config import JOPATConfig

PRESETS = ("tiny", "paper", "paper_architecture")
# Set from the LeRobot features, never by hand: a mismatch would only show as a shape error in the model.
FROM_FEATURES = ("action_dim", "state_dim", "num_views")

__all__ = ["JOPATLeRobotConfig", "PRESETS", "refuse_missing_local_path"]


def looks_local(name) -> bool:
    """Whether ``name`` can only mean a local folder, never a hub repo id (``owner/name``): an
    absolute path, ``~``, a name starting with ``.`` or ``runs``, a backslash or more than one ``/``."""
    s = os.fspath(name)
    return os.path.isabs(s) or s.startswith((".", "~", "runs")) or "\\" in s or s.count("/") > 1


def refuse_missing_local_path(name) -> None:
    """Raise ``FileNotFoundError`` for a local-looking path that does not exist, before LeRobot sends it
    to the hub (an ``HFValidationError``, or five network retries, for what is a typo in a path)."""
    s = os.fspath(name)
    if looks_local(s) and not os.path.isdir(s):
        raise FileNotFoundError(f"pretrained_name_or_path={s!r}: expected a local model folder (config.json + "
                                f"model.safetensors), found no such directory; a hub repo id has the form owner/name")


@PreTrainedConfig.register_subclass("jopat")
@dataclass
class JOPATLeRobotConfig(PreTrainedConfig):
    """LeRobot policy config of JOPAT.

    Args:
        preset: the :class:`~jopat_rl.JOPATConfig` classmethod to start from.
        overrides: ``JOPATConfig`` fields to change (JSON on the command line, e.g.
            ``--policy.overrides='{"depth": 1, "executed_prefix": 4}'``); ``action_dim``,
            ``state_dim`` and ``num_views`` come from the features and may not be set here.
        camera_keys: the cameras fed to the model, first = the tracked camera whose frames give the
            future latents and tracks; ``None``: every visual input feature, in their order.
        use_state: feed ``observation.state`` to the model (``state_dim`` = its width); ``None``
            (default): when the features have it, as the recipes do with a dataset's state. ``false``
            is the paper's choice, which also lets one policy serve a sim env and a real arm whose
            state differ.
        optimizer_*: AdamW settings of LeRobot's training preset (``TrainConfig.paper_finetune``'s).
    """

    preset: str = "tiny"
    overrides: dict[str, Any] = field(default_factory=dict)
    camera_keys: list[str] | None = None
    use_state: bool | None = None

    # JOPAT normalises actions (and the state) itself, with min/max statistics stored in the world
    # model's buffers (set from the dataset stats at construction); frames go in as uint8. So the
    # LeRobot processors pass every feature through unchanged: normalising twice would be wrong.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        if self.preset not in PRESETS:
            raise ValueError(f"policy.preset={self.preset!r} is not one of {PRESETS}")
        if isinstance(self.overrides, str):  # a JSON string from a config file written by hand
            self.overrides = json.loads(self.overrides)
        if not isinstance(self.overrides, dict):
            raise ValueError(f"policy.overrides: expected a mapping of JOPATConfig fields, got {self.overrides!r}")
        names = {f.name for f in dataclasses.fields(JOPATConfig)}
        unknown = sorted(set(self.overrides) - names)
        if unknown:
            raise ValueError(f"policy.overrides: {unknown} are not JOPATConfig fields; its fields are {sorted(names)}")
        derived = sorted(set(self.overrides) & set(FROM_FEATURES))
        if derived:
            raise ValueError(f"policy.overrides: {derived} come from the dataset / env features "
                             f"(action, observation.state, the cameras); do not set them")
        self.jopat_config()  # every JOPATConfig problem now, not at the first batch

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs):
        """LeRobot's ``from_pretrained``; a local path that does not exist is refused at once, offline."""
        refuse_missing_local_path(pretrained_name_or_path)
        return super().from_pretrained(pretrained_name_or_path, *args, **kwargs)

    # --- the project's config -----------------------------------------------------------------
    def jopat_config(self, action_dim: int | None = None, state_dim: int | None = None,
                     num_views: int | None = None) -> JOPATConfig:
        """The :class:`~jopat_rl.JOPATConfig` this policy is: ``preset`` + ``overrides`` + the feature
        dims (given, or read from ``input_features`` / ``output_features``)."""
        derived = {"action_dim": action_dim, "state_dim": state_dim, "num_views": num_views}
        if action_dim is None and self.action_feature is not None:
            derived["action_dim"] = int(self.action_feature.shape[0])
        if state_dim is None:
            state = self.robot_state_feature
            use = self.use_state if self.use_state is not None else state is not None
            derived["state_dim"] = int(state.shape[0]) if use and state is not None else 0
        if num_views is None and self.input_features:
            derived["num_views"] = max(1, len(self.cameras))
        derived = {k: v for k, v in derived.items() if v is not None}
        return getattr(JOPATConfig, self.preset)(**{**self.overrides, **derived})

    def follow_dataset(self, meta) -> None:
        """Take from a LeRobot dataset's metadata (``LeRobotDatasetMetadata``) what the recipes take
        from the same dataset (:func:`recipes.common.stages.task_conditioning`): the state when it has
        ``observation.state`` and ``use_state`` is not set; for two or more tasks, unless
        ``overrides`` sets ``task_conditioning``, the learned task embedding over the dataset's task
        strings in their ``task_index`` order. Names given in ``overrides`` must be the dataset's.
        What is used is logged; the choices are written into this config (so ``config.json`` keeps them)."""
        import logging

        names = [str(n) for n in meta.tasks.sort_values("task_index").index] if meta.tasks is not None else []
        if self.use_state is None:
            self.use_state = OBS_STATE in meta.features
        ov = dict(self.overrides)
        if "task_conditioning" not in ov:
            ov["task_conditioning"] = "embedding" if len(names) > 1 else "none"
        if ov["task_conditioning"] != "none":
            given = list(ov.get("task_names") or [])
            if given and given != names:
                raise ValueError(f"policy.overrides task_names {given[:3]}... ({len(given)}) differ from the "
                                 f"dataset's tasks {names[:3]}... ({len(names)}); leave them out to take the dataset's")
            ov["task_names"] = names
        self.overrides = ov
        c = self.jopat_config()
        logging.info("policy jopat follows the dataset: cameras %s, state_dim %d (use_state=%s), "
                     "task_conditioning %s over %d task(s)", self.cameras, c.state_dim, self.use_state,
                     c.task_conditioning, len(c.task_names))

    @property
    def cameras(self) -> list[str]:
        """The camera feature keys fed to the model, the tracked one first."""
        return list(self.camera_keys) if self.camera_keys else list(self.image_features)

    # --- LeRobot's interface --------------------------------------------------------------------
    @property
    def observation_delta_indices(self) -> list[int]:
        c = self.jopat_config()
        last = max(c.future_offset + c.latent_frames - 1, c.track_horizon)
        return list(range(1 - c.obs_history, last + 1))

    def observation_delta_indices_for(self, key: str, meta=None) -> list[int] | None:
        """The frames of observation ``key`` the policy reads, for ``delta_timestamps``: the tracked camera's
        full clip (:attr:`observation_delta_indices`), the other cameras' history ``t-1, t``, the state's
        current step; ``None`` for a key it does not read (an unused camera, the state without
        ``use_state``), which LeRobot then loads at the current step only instead of as a 21-frame clip.
        ``meta`` (the dataset's metadata) stands in for the features before ``make_policy`` sets them."""
        c = self.jopat_config()
        cams = self.cameras or (list(meta.camera_keys) if meta is not None else [])
        if cams and key == cams[0]:
            return self.observation_delta_indices
        if key in cams:
            return list(range(1 - c.obs_history, 1))
        features = self.input_features or (meta.features if meta is not None else {})
        use_state = self.use_state if self.use_state is not None else OBS_STATE in features
        return [0] if key == OBS_STATE and use_state else None

    def delta_timestamps(self, meta) -> dict[str, list[float]] | None:
        """LeRobot's ``delta_timestamps`` for dataset ``meta``: the action chunk and, per observation key,
        only the frames the policy reads (:meth:`observation_delta_indices_for`). LeRobot's own
        ``resolve_delta_timestamps`` gives every ``observation.*`` key the tracked camera's clip."""
        out = {ACTION: [i / meta.fps for i in self.action_delta_indices]} if ACTION in meta.features else {}
        for key in meta.features:
            idx = self.observation_delta_indices_for(key, meta) if key.startswith(OBS_PREFIX) else None
            if idx is not None:
                out[key] = [i / meta.fps for i in idx]
        return out or None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.jopat_config().action_horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, betas=tuple(self.optimizer_betas), eps=self.optimizer_eps,
                           weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        cams = self.cameras
        if not cams:
            raise ValueError(f"policy jopat needs at least one camera (a VISUAL feature such as "
                             f"observation.images.front); the input features are {list(self.input_features or {})}")
        missing = [k for k in cams if k not in self.image_features]
        if missing:
            raise ValueError(f"policy.camera_keys {missing} are not visual input features; "
                             f"those are {list(self.image_features)}")
        if self.action_feature is None or len(self.action_feature.shape) != 1:
            raise ValueError(f"policy jopat needs a vector feature {ACTION!r} (FeatureType.ACTION); "
                             f"the output features are {self.output_features}")
        if self.use_state and self.robot_state_feature is None:
            raise ValueError(f"policy.use_state=true needs the input feature {OBS_STATE!r} (FeatureType.STATE)")
        shapes = {k: tuple(self.image_features[k].shape) for k in cams}
        for k, s in shapes.items():
            if len(s) != 3 or s[0] != 3:
                raise ValueError(f"camera {k!r}: expected shape (3, H, W), found {s}")
        self.jopat_config()  # the feature dims against the preset and overrides


def _per_key_delta_timestamps(resolve):
    """LeRobot's ``resolve_delta_timestamps`` (``make_dataset``'s, hence ``lerobot-train``'s), but for a JOPAT
    policy config its :meth:`JOPATLeRobotConfig.delta_timestamps`, per key; LeRobot 0.4.4 has no per-key hook,
    and every other policy type gets LeRobot's own answer."""
    def resolve_delta_timestamps(cfg, ds_meta):
        if isinstance(cfg, JOPATLeRobotConfig):
            return cfg.delta_timestamps(ds_meta)
        return resolve(cfg, ds_meta)

    resolve_delta_timestamps.jopat_per_key = True
    return resolve_delta_timestamps


def _install_per_key_delta_timestamps() -> None:
    from lerobot.datasets import factory

    if not getattr(factory.resolve_delta_timestamps, "jopat_per_key", False):
        factory.resolve_delta_timestamps = _per_key_delta_timestamps(factory.resolve_delta_timestamps)


_install_per_key_delta_timestamps()

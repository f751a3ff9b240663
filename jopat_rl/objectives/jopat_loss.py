"""JOPATLoss: the joint denoising objective of section 3.3 as a TorchRL ``LossModule``.

For each diffused part ``m`` of the world model (:attr:`JOPATWorldModel.parts`, in sequence
order) an independent ``tau_m`` is drawn per sample, ``x_tau = sqrt(abar) x_0 + sqrt(1 - abar) eps`` is formed, and the MSE against the
modality's target is taken on actions, visual latents and track coordinates: ``eps`` for the
paper's epsilon prediction, or ``x_0`` / diffusers' velocity when ``JOPATConfig.prediction_type``
says so for that modality (:meth:`~jopat_rl.modules.DDIMSampler.training_target`); visibility
logits get a BCE. Each part gives its target and its loss terms
(:meth:`ModalityPart.target`, :meth:`ModalityPart.loss_terms`), so a new modality trains without
a change here. The returned terms are already weighted (``lambda_*`` arguments, by default the
parts' weights, i.e. the config's lambdas), so the training loss is the sum of the ``loss_*``
entries (TorchRL convention).

Action-free samples (``is_action_free=True``): their action tokens get pure noise at
``tau_a = T - 1``, are removed as attention keys, their ``tau_a`` embedding is detached and
their action error is masked out. Their action values therefore reach neither the loss nor
any gradient; this is ``L_V`` of the paper. Padding masks drop chunk steps, track steps and
future frames that run past an episode's end.

The window shapes come from the world model's :class:`~jopat_rl.JOPATConfig` (build the data
with :meth:`WindowSpec.from_config(cfg) <jopat_rl.data.windows.WindowSpec.from_config>`): a batch
whose ``pixels_history``, ``future_pixels``, ``action_chunk``, ``tracks`` or ``visibility`` has
another shape is refused before any compute, naming the key, the expected and the found shape
and the config fields behind it.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import JOPATWorldModel
    >>> from jopat_rl.objectives import JOPATLoss
    >>> cfg = JOPATConfig.tiny()
    >>> loss = JOPATLoss(JOPATWorldModel(cfg))
    >>> B = 2
    >>> batch = TensorDict({
    ...     "pixels_history": torch.randint(0, 256, (B, 2, 3, 64, 64), dtype=torch.uint8),
    ...     "future_pixels": torch.randint(0, 256, (B, 2, 3, 64, 64), dtype=torch.uint8),
    ...     "tracks": torch.rand(B, 19, 100, 2) * 64,
    ...     "visibility": torch.ones(B, 19, 100, dtype=torch.bool),
    ...     "action_chunk": torch.rand(B, 19, 4) * 2 - 1,
    ... }, batch_size=[B])
    >>> out = loss(batch)
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_action', 'loss_latent', 'loss_track', 'loss_visibility']
    >>> total = sum(v for k, v in out.items() if k.startswith("loss_"))
    >>> JOPATLoss(loss.world_model, lambda_track=0.5).loss_weights  # coefficients as arguments, TorchRL style
    {'action': 1.0, 'latent': 1.0, 'track': 0.5, 'visibility': 1.0}
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from jopat_rl import keys
from jopat_rl.modules.modality import masked_mean, optional_mask
from jopat_rl.modules.world_model import JOPATWorldModel
from jopat_rl.validation import check_shape, require


class JOPATLoss(LossModule):
    """Joint denoising MSE (actions, latents, tracks) + visibility BCE, with action-free masking.

    Args:
        world_model: the :class:`~jopat_rl.modules.JOPATWorldModel` to train.
        lambda_action, lambda_latent, lambda_track, lambda_visibility: weights of the ``loss_*``
            terms; None: the part's ``loss_weight`` (the config's ``lambda_*``).
        loss_weights: weights of other parts by name (e.g. a modality added from outside the package).
        window_spec: the :class:`~jopat_rl.data.windows.WindowSpec` the training windows were cut with
            (optional): refused unless it is the world model's config's, since windows built for
            another ``future_offset`` have the same shapes and would train silently.

    Keys are set with :meth:`set_keys`, e.g. ``loss.set_keys(action_chunk="actions")``; a part's key
    name that is no accepted key is read from the batch as it is.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (defaults from :mod:`jopat_rl.keys`).

        Attributes:
            pixels_history: conditioning frames ``uint8 [B, 2, 3, H, W]``.
            state: proprioception ``[B, S]`` (read only when ``state_dim > 0``).
            task_index: task index ``long [B]`` (read only with task conditioning).
            future_latent: precomputed target latents ``[B, 2, C, h, w]``; preferred if present.
            future_pixels: future frames ``uint8 [B, 2, 3, H, W]``, encoded by the frozen encoder.
            tracks: pixel tracks ``[B, H_p, N, 2]``.
            visibility: ``bool [B, H_p, N]``.
            action_chunk: raw actions ``[B, K, A]``.
            action_mask: ``bool [B, K]``, False past the episode end (optional).
            track_mask: ``bool [B, H_p]`` (optional).
            future_mask: ``bool [B]`` (optional).
            is_action_free: ``bool [B]`` (optional; absent means every sample has actions).
        """

        pixels_history: NestedKey = keys.PIXELS_HISTORY
        state: NestedKey = keys.STATE
        task_index: NestedKey = keys.TASK_INDEX
        future_latent: NestedKey = keys.FUTURE_LATENT
        future_pixels: NestedKey = keys.FUTURE_PIXELS
        tracks: NestedKey = keys.TRACKS
        visibility: NestedKey = keys.VISIBILITY
        action_chunk: NestedKey = keys.ACTION_CHUNK
        action_mask: NestedKey = keys.ACTION_MASK
        track_mask: NestedKey = keys.TRACK_MASK
        future_mask: NestedKey = keys.FUTURE_MASK
        is_action_free: NestedKey = keys.IS_ACTION_FREE

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, world_model: JOPATWorldModel, *, lambda_action: float | None = None,
                 lambda_latent: float | None = None, lambda_track: float | None = None,
                 lambda_visibility: float | None = None, loss_weights: dict[str, float] | None = None,
                 window_spec=None):
        super().__init__()
        if window_spec is not None:
            window_spec.check_config(world_model.cfg, "JOPATLoss window_spec: the windows")
        self.world_model = world_model
        given = {"action": lambda_action, "latent": lambda_latent, "track": lambda_track,
                 "visibility": lambda_visibility, **(loss_weights or {})}
        parts = world_model.parts
        unknown = sorted(n for n, w in given.items() if w is not None and n not in parts)
        if unknown:
            raise ValueError(f"JOPATLoss: loss weights for {unknown}, but the world model's parts are {list(parts)}")
        self.loss_weights = {n: float(p.loss_weight if given.get(n) is None else given[n]) for n, p in parts.items()}
        negative = {n: w for n, w in self.loss_weights.items() if not w >= 0}
        if negative:
            raise ValueError(f"JOPATLoss: loss weights must be >= 0, got {negative}")
        infinite = {f"lambda_{n}": w for n, w in self.loss_weights.items() if w == float("inf")}
        if infinite:  # an inf weight makes the summed loss inf, or NaN where its term is zero
            raise ValueError(f"JOPATLoss: loss weights must be finite, got {infinite}")
        self.out_keys = [f"loss_{n}" for n in parts]

    def _key(self, name: str) -> NestedKey:
        """The batch key of a part's key name: the accepted key of that name, else the name itself."""
        return getattr(self.tensor_keys, name, name)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.pixels_history, *(self._key(n) for p in self.world_model.parts.values() for n in p.in_keys())]

    # --- window shapes ----------------------------------------------------------------------------
    def _check_windows(self, td: TensorDictBase) -> None:
        """Refuse windows built for another config (e.g. another ``action_horizon`` or ``track_horizon``)."""
        k, cfg = self.tensor_keys, self.world_model.cfg
        expected = [(k.pixels_history, cfg.pixels_history_shape,
                     f"obs_history={cfg.obs_history}, num_views={cfg.num_views}, image_size={cfg.image_size}")]
        for part in self.world_model.parts.values():
            expected += part.windows(td, self._key)
        for key, shape, fields in expected:
            value = td.get(key, None)
            if value is None:  # a missing key is named where it is required
                continue
            try:
                check_shape(str(key), value, shape)
            except ValueError as err:
                raise ValueError(f"{err}: the world model's JOPATConfig has {fields}; build the windows with "
                                 f"WindowSpec.from_config(cfg) of the model's config") from None

    def _targets(self, td: TensorDictBase, action_free: torch.Tensor) -> tuple[dict, dict]:
        """Clean normalised targets ``x0`` and validity masks per part (window shapes were checked by
        :meth:`_check_windows`)."""
        x0, masks = {}, {}
        for name, part in self.world_model.parts.items():
            x0[name], masks[name] = part.target(td, self._key, action_free)
        return x0, masks

    # --- forward -----------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k, model, cfg = self.tensor_keys, self.world_model, self.world_model.cfg
        if tensordict.batch_dims == 0:
            raise ValueError("JOPATLoss: the TensorDict has batch_size=[] (no batch dimension); build it with "
                             "batch_size=[B], e.g. TensorDict({...}, batch_size=[B]), so that each entry is [B, ...]")
        if tensordict.batch_dims != 1:
            tensordict = tensordict.reshape(-1)
        b = tensordict.batch_size[0]
        if b == 0:
            raise ValueError("JOPATLoss: the batch is empty (B=0); sample at least one window")
        self._check_windows(tensordict)
        pixels = require(tensordict, k.pixels_history)
        state = require(tensordict, k.state) if cfg.state_dim > 0 else None
        task = require(tensordict, k.task_index) if cfg.task_conditioning != "none" else None
        cond = model.encode_observation(pixels, state, task)
        action_free = optional_mask(tensordict, k.is_action_free, (b,), pixels.device, default=False)
        x0, masks = self._targets(tensordict, action_free)
        sampler = model.sampler
        device = cond.device

        noisy, target, timesteps = {}, {}, {}
        for m in model.modalities:
            t = sampler.sample_timesteps(b, device=device)
            eps = torch.randn_like(x0[m])
            if m == "action":
                # L_V: the action branch sees pure noise at the last timestep.
                t = torch.where(action_free, torch.full_like(t, sampler.num_train_timesteps - 1), t)
            noisy[m] = sampler.add_noise(x0[m], eps, t)
            target[m], timesteps[m] = sampler.training_target(m, x0[m], eps, t), t
        # Without an is_action_free entry no sample is action-free: no mask. With it the mask is
        # passed as is (all-False gives bitwise the result of none), not after a host sync on .any().
        keep = None if tensordict.get(k.is_action_free, None) is None else {"action": ~action_free}
        pred = model.denoise(noisy, timesteps, cond, keep=keep)

        out = {}
        for name, part in model.parts.items():
            terms = part.loss_terms(pred[name], target.get(name, x0[name]), masks[name])
            out[f"loss_{name}"] = self.loss_weights[name] * terms.pop(f"loss_{name}")
            out.update(terms)
        out["action_free_fraction"] = action_free.float().mean()
        return TensorDict(out, batch_size=[])


__all__ = ["JOPATLoss", "masked_mean"]

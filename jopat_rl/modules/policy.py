"""The JOPAT policy as TorchRL modules: a chunk actor plus receding-horizon execution.

:class:`JOPATActor` reads the frame history (and optional state / task index) from an env
tensordict and writes an action chunk ``[K, A]`` in raw action units; on request it also
writes the sampled tracks (pixels), visibility logits and latents. :func:`make_jopat_policy`
wraps it in torchrl's ``MultiStepActorWrapper(replan_interval=8)``: the model is called
once, the first 8 actions of the chunk are executed one per env step, then it replans. That wrapper is
the one chunk executor of the project: the evaluator runs it per env slot
(:mod:`jopat_rl.evaluation.policy_runner`) and the LeRobot plugin's ``select_action`` carries its state
from call to call.
The normalisation statistics live in the world model's buffers, so saving the policy's
``state_dict`` (or :meth:`JOPATWorldModel.save`) keeps them.

:func:`jopat_rl.transforms.make_policy_transforms` gives the env-side transforms the policy
expects (``InitTracker`` for the replanning counter and ``CatFrames`` for ``o_{t-1:t}``).

Examples:
    >>> import torch
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import JOPATWorldModel, make_jopat_policy
    >>> from tensordict import TensorDict
    >>> cfg = JOPATConfig.tiny()
    >>> policy = make_jopat_policy(JOPATWorldModel(cfg))
    >>> td = TensorDict({"pixels_history": torch.zeros(1, 2, 3, 64, 64, dtype=torch.uint8),
    ...                  "is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
    >>> policy(td)["action"].shape
    torch.Size([1, 4])
"""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from jopat_rl import keys
from jopat_rl.devices import SAMPLING_PRECISIONS, check_generator, make_generator, module_device
from jopat_rl.modules.world_model import JOPATWorldModel
from jopat_rl.validation import check_finite, require


class JOPATActor(TensorDictModuleBase):
    """``pixels_history [*B, T, 3, H, W]`` (+ ``state``, ``task_index``) -> ``action_chunk [*B, K, A]``.

    Args:
        world_model: the trained model.
        return_predictions: also write ``pred_tracks``, ``pred_visibility``, ``pred_latent``.
        pixels_key, state_key, task_key, action_chunk_key: tensordict keys, to rewire without subclassing.
        generator: optional ``torch.Generator`` for reproducible sampling, on the model's device.
        seed: instead of ``generator``: the actor makes its generator from ``seed`` on the model's
            device at its first call (CUDA sampling rejects a CPU generator).
        noise_key: an optional entry of the input holding the DDIM start noise per modality
            (``{"action": [*B, K, A], ...}``, :meth:`JOPATWorldModel.sample_shapes`); present, it replaces the draw
            from ``generator``, so every row can carry its own noise stream (per-episode noise of the parallel
            evaluator, :mod:`jopat_rl.evaluation.policy_runner`, independent of how rows are batched).
        fast: sample with the optimised path (``JOPATWorldModel.predict(..., fast=True)``).
        precision: ``"fp32"`` (default), or ``"bf16"`` / ``"auto"`` autocast of the network while
            sampling (:func:`jopat_rl.devices.sampling_autocast`); the DDIM update stays fp32.

    The observations are moved to the model's device and the outputs written back on the
    tensordict's device (the env's, usually the CPU), so one actor serves a CPU env with a GPU model.
    """

    def __init__(
        self,
        world_model: JOPATWorldModel,
        *,
        return_predictions: bool = False,
        pixels_key=keys.PIXELS_HISTORY,
        state_key=keys.STATE,
        task_key=keys.TASK_INDEX,
        action_chunk_key=keys.ACTION_CHUNK,
        noise_key="sampling_noise",
        generator: torch.Generator | None = None,
        seed: int | None = None,
        fast: bool = False,
        precision: str | None = None,
    ):
        super().__init__()
        if generator is not None and seed is not None:
            raise ValueError("JOPATActor: give a generator or a seed, not both")
        if precision not in (None, *SAMPLING_PRECISIONS):
            raise ValueError(f"precision: expected one of {list(SAMPLING_PRECISIONS)}, got {precision!r}")
        cfg = world_model.cfg
        self.fast = fast
        self.precision = precision
        self.seed = seed
        self.world_model = world_model
        self.return_predictions = return_predictions
        self.generator = generator
        self.last_output: TensorDictBase | None = None
        self.pixels_key, self.state_key, self.task_key = pixels_key, state_key, task_key
        self.action_chunk_key = action_chunk_key
        self.noise_key = noise_key
        self.in_keys = [pixels_key]
        if cfg.state_dim > 0:
            self.in_keys.append(state_key)
        if cfg.task_conditioning != "none":
            self.in_keys.append(task_key)
        self.out_keys = [action_chunk_key]
        if return_predictions:  # what the model samples: its diffused modalities, and the visibility head
            made = set(world_model.modalities) | ({"visibility"} if cfg.has_visibility else set())
            self.out_keys += [key for key, name in _PREDICTIONS if name in made]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.world_model.cfg
        hint = " (add jopat_rl.transforms.make_policy_transforms to the env)"
        pixels = require(tensordict, self.pixels_key, hint)
        batch_shape = tensordict.batch_size
        frame_shape = cfg.pixels_history_shape  # (T, 3, H, W); (T, V, 3, H, W) for V > 1 cameras
        if tuple(pixels.shape[len(batch_shape) :]) != frame_shape:
            raise ValueError(
                f"key {self.pixels_key!r}: expected shape {[*batch_shape, *frame_shape]} "
                f"(batch {list(batch_shape)} + {cfg.obs_history} frames of {cfg.num_views} view(s) of "
                f"3x{cfg.image_size}x{cfg.image_size}), "
                f"got {list(pixels.shape)}"
            )
        flat = lambda x: x.reshape(-1, *x.shape[len(batch_shape) :])  # noqa: E731
        state = task = None
        if cfg.state_dim > 0:
            state = flat(require(tensordict, self.state_key))
            check_finite(str(self.state_key), state)
        if cfg.task_conditioning != "none":
            task = flat(require(tensordict, self.task_key, " (a task-conditioned model: build the env with "
                                        "make_policy_transforms(cfg, task=...))")).reshape(-1)
        device = module_device(self.world_model)
        on_model = lambda x: None if x is None else x.to(device, non_blocking=True)  # noqa: E731
        noise = tensordict.get(self.noise_key, None) if self.noise_key is not None else None
        if noise is not None:
            noise = {k: on_model(flat(v)) for k, v in noise.items()}
        out = self.world_model.predict(on_model(flat(pixels)), on_model(state), on_model(task),
                                       generator=None if noise is not None else self._generator(device),
                                       fast=self.fast, precision=self.precision, noise=noise)
        back = tensordict.device if tensordict.device is not None else pixels.device
        unflat = lambda x: x.reshape(*batch_shape, *x.shape[1:]).to(back)  # noqa: E731
        tensordict.set(self.action_chunk_key, unflat(out["action"]))
        if self.return_predictions:
            for key, name in _PREDICTIONS:
                if name in out:
                    tensordict.set(key, unflat(out[name]))
        self.last_output = tensordict
        return tensordict

    def _generator(self, device: torch.device) -> torch.Generator | None:
        """The sampling generator, made from ``seed`` on the model's device the first time (again if
        the model moved)."""
        if self.seed is not None and (self.generator is None or self.generator.device.type != device.type):
            self.generator = make_generator(device, self.seed)
        check_generator(self.generator, device)
        return self.generator


_PREDICTIONS = ((keys.PRED_TRACKS, "track"), (keys.PRED_VISIBILITY, "visibility"), (keys.PRED_LATENT, "latent"))


class RecedingHorizonWrapper(MultiStepActorWrapper):
    """``MultiStepActorWrapper`` that also serves unbatched envs (batch size ``[]``).

    torchrl's wrapper selects the envs to replan with a boolean index, which adds a dim to
    an unbatched tensordict; here such a tensordict is viewed as a batch of one instead.
    torchrl's wrapper also keeps only the action chunk of each replanning call; this one
    carries the actor's predictions (``pred_tracks`` ...) along with the chunk they belong to.
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not tensordict.batch_dims:
            out = self.forward(tensordict.unsqueeze(0))
            return tensordict.update(out.squeeze(0))
        if tensordict.batch_size.numel() == 0:  # (TensorDict.numel() reports 1 for an empty batch)
            raise ValueError(f"the batch is empty (batch_size={list(tensordict.batch_size)}); give at least one "
                             f"observation")
        if tensordict.get(self.init_key, None) is None:  # torchrl's own message names no fix
            raise KeyError(
                f"key {self.init_key!r} is missing: the receding-horizon policy needs the env's reset flag "
                f"(torchrl InitTracker) and the o_(t-1:t) history (CatFrames). Build the env with "
                f"jopat_rl.transforms.make_policy_transforms(cfg), e.g. "
                f"TransformedEnv(env, make_policy_transforms(model.cfg))")
        self.actor.last_output = None
        tensordict = super().forward(tensordict)
        replanned = self.actor.last_output
        if replanned is not None and self.actor.return_predictions:
            # Rows whose counter restarted are the ones the actor was just called on.
            rows = (tensordict.get(self.counter_key) == 1).reshape(tensordict.shape)
            for key, _ in _PREDICTIONS:
                new = replanned.get(key, None)
                if new is None:
                    continue
                cached = tensordict.get(key, None)
                if cached is None:
                    cached = new.new_zeros(*tensordict.shape, *new.shape[1:])
                cached = cached.clone()
                cached[rows] = new
                tensordict.set(key, cached)
        return tensordict


def make_jopat_policy(
    world_model: JOPATWorldModel | str | os.PathLike,
    *,
    replan_interval: int | None = None,
    return_predictions: bool = False,
    action_key=keys.ACTION,
    **actor_kwargs,
) -> RecedingHorizonWrapper:
    """Receding-horizon JOPAT policy: sample ``K`` actions, execute ``replan_interval``, replan.

    ``replan_interval`` defaults to ``cfg.executed_prefix`` (8 in the paper). The env must
    carry an ``is_init`` entry (torchrl ``InitTracker``), see :func:`jopat_rl.transforms.make_policy_transforms`.

    ``world_model`` may also be a path: a ``save_pretrained`` directory or a ``JOPATWorldModel.save`` file
    (:meth:`JOPATWorldModel.load`, which refuses files that need pickle), loaded on the CPU in eval mode.
    """
    if isinstance(world_model, (str, os.PathLike)):
        world_model = JOPATWorldModel.load(world_model).eval()
    cfg = world_model.cfg
    actor = JOPATActor(world_model, return_predictions=return_predictions, **actor_kwargs)
    return RecedingHorizonWrapper(
        actor,
        n_steps=cfg.action_horizon,
        action_keys=[action_key],
        chunk_keys=[actor.action_chunk_key],
        replan_interval=replan_interval or cfg.executed_prefix,
    )


__all__ = ["JOPATActor", "RecedingHorizonWrapper", "make_jopat_policy"]

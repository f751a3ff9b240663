"""``JOPATLeRobotPolicy``: JOPAT as a LeRobot ``PreTrainedPolicy``, over the same modules as the TorchRL front door.

The policy holds one :class:`~jopat_rl.modules.JOPATWorldModel` (``self.model``) built from
:meth:`JOPATLeRobotConfig.jopat_config`; training runs the project's :class:`~jopat_rl.objectives.JOPATLoss`
and acting runs ``JOPATWorldModel.predict``, so a LeRobot-trained policy and a TorchRL-trained one
are the same network with the same state dict (under the ``model.`` prefix here).

**From a LeRobot batch to a JOPAT batch** (``forward``). With the config's ``delta_timestamps``
LeRobot hands the tracked camera as a clip ``[B, n, 3, h, w]`` of the frames ``t-1 .. t + max(H + 1, H_p)``
(the other cameras as their history ``t-1, t``, or the same clip)
(float in ``[0, 1]``; padded past either episode end by repeating the edge frame, flagged by
``<camera>_is_pad``) and the actions ``a_{t:t+K-1}`` with ``action_is_pad``. From those:

* ``pixels_history`` = the frames ``t-1, t`` (all cameras), ``future_pixels`` = ``t+H, t+H+1`` of
  the tracked (first) camera, ``future_mask`` = neither is padding;
* ``tracks`` / ``visibility``: the project's :class:`~jopat_rl.tracks.lucas_kanade.LucasKanadeTracker`
  runs on the tracked camera's frames ``t .. t+H_p`` (the unpadded ones) from the
  :func:`~jopat_rl.tracks.grid.query_grid` on ``o_t``, through
  :func:`~jopat_rl.data.windows.compute_window_tracks`, the same code and padding rule as the
  project's own windows; ``track_mask`` = not padding. This is the real track target, computed in
  LeRobot's loop (on the CPU, ~ms per sample at 64x64), not a masked-out branch: LeRobot's dataset
  has no track column, and caching tracks per (episode, anchor) would need a side file that
  ``lerobot-train`` knows nothing of;
* ``action_chunk`` = ``action``, ``action_mask`` = ``~action_is_pad``; ``state`` (``use_state``) =
  ``observation.state`` at ``t``; ``task_index`` from the batch's ``task`` strings when the config
  conditions on tasks.

Frames are resized to ``image_size`` (antialiased bilinear) and turned back into uint8, the
encoders' input.

**Acting** (``select_action``): each call pushes the current frames into a two-frame history per
camera (the first call repeats the frame, as ``CatFrames(padding="same")`` does for the TorchRL
policy) and runs the TorchRL policy of :func:`~jopat_rl.modules.make_jopat_policy` on this module's
model: torchrl's ``MultiStepActorWrapper``, the project's one chunk executor, samples a ``K``-action
chunk at the episode start and every ``executed_prefix`` steps and executes it one action per call. Its
state (the replanning counter and the cached chunk) is carried from call to call and cleared by
``reset``.

**Files**: ``save_pretrained`` is LeRobot's (``config.json`` + ``model.safetensors``, no pickle); the
frozen target encoder, whose weights live in their own folder, is left out, written atomically, and
``from_pretrained`` refuses weights whose keys or shapes disagree with the config instead of
LeRobot's default of loading what matches and logging the rest.
"""
from __future__ import annotations

import os
from collections import deque
from pathlib import Path

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from tensordict import TensorDict
from torch import Tensor

from jopat_rl import keys as K
from jopat_rl.config import JOPATConfig
from jopat_rl.lerobot.configuration_jopat import JOPATLeRobotConfig, refuse_missing_local_path
from jopat_rl.modules.world_model import FROZEN_PREFIX, JOPATWorldModel
from jopat_rl.tracks.grid import query_grid

__all__ = ["JOPATLeRobotPolicy", "lerobot_batch_to_jopat"]

_PREFIX = "model."  # the world model's attribute name: its state-dict keys start with it


def _check_frame_values(frames: Tensor, key: str) -> None:
    """Refuse frames that are neither uint8 nor LeRobot's float ``[0, 1]`` (what its dataloader gives):
    float ``[0, 255]``, ``[-1, 1]``, uint16 or NaN frames would otherwise saturate without a word."""
    if frames.dtype == torch.uint8:
        return
    if not frames.is_floating_point():
        raise ValueError(f"camera {key!r}: expected uint8 or float frames in [0, 1] (LeRobot's images), "
                         f"found dtype {frames.dtype}")
    if frames.numel() == 0:
        return
    if not bool(torch.isfinite(frames).all()):
        raise ValueError(f"camera {key!r}: expected float frames in [0, 1], found NaN or inf values")
    lo, hi = float(frames.min()), float(frames.max())
    if lo < 0.0 or hi > 1.0:
        raise ValueError(f"camera {key!r}: expected float frames in [0, 1] (LeRobot's images), found values "
                         f"in [{lo:g}, {hi:g}]; give uint8 frames or divide by 255")


def _to_uint8(frames: Tensor, size: int, key: str) -> Tensor:
    """LeRobot frames (float ``[0, 1]`` or uint8, ``[..., 3, h, w]``) -> uint8 ``[..., 3, size, size]``."""
    if frames.ndim < 4 or frames.shape[-3] != 3:
        raise ValueError(f"key {key!r}: expected frames [B, (T,) 3, H, W], got {list(frames.shape)}")
    _check_frame_values(frames, key)
    lead = frames.shape[:-3]
    x = frames.reshape(-1, *frames.shape[-3:])
    if x.dtype != torch.uint8:
        x = x.float() * 255.0
    elif tuple(x.shape[-2:]) == (size, size):
        return frames
    if tuple(x.shape[-2:]) != (size, size):
        x = F.interpolate(x.float(), size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    x = x.round().clamp(0, 255).to(torch.uint8)
    return x.reshape(*lead, 3, size, size)


def _task_index(batch: dict, task_names, n: int, device) -> Tensor:
    tasks = batch.get("task")
    if tasks is None:
        raise KeyError(f"key 'task' is missing: this policy conditions on tasks {list(task_names)}")
    tasks = [tasks] * n if isinstance(tasks, str) else list(tasks)
    unknown = sorted({t for t in tasks if t not in task_names})
    if unknown:
        raise ValueError(f"key 'task': {unknown} are not among the policy's task_names {list(task_names)}")
    return torch.tensor([list(task_names).index(t) for t in tasks], device=device)


def _clip(batch: dict, key: str, size: int, lengths: tuple[int, ...]) -> Tensor:
    """Camera ``key``'s uint8 clip ``[B, n, 3, size, size]``, of one of the lengths ``lengths``: the full
    observation clip, or, for a camera other than the tracked one, its history alone
    (:meth:`JOPATLeRobotConfig.observation_delta_indices_for`)."""
    if key not in batch:
        raise KeyError(f"key {key!r} is missing from the batch; it has {sorted(batch)}")
    clip = _to_uint8(batch[key], size, key)
    if clip.ndim != 5 or clip.shape[1] not in lengths:
        raise ValueError(f"key {key!r}: expected a clip [B, {' or '.join(map(str, lengths))}, 3, H, W] "
                         f"(delta_timestamps of observation_delta_indices_for), got {list(batch[key].shape)}; "
                         f"train through lerobot-train or build the dataset with resolve_delta_timestamps(config, meta)")
    return clip


def lerobot_batch_to_jopat(batch: dict, config: JOPATLeRobotConfig, tracker, queries: Tensor,
                           jopat_cfg: JOPATConfig | None = None) -> TensorDict:
    """A LeRobot training batch (``delta_timestamps`` of ``config``) -> the JOPAT batch that
    :class:`~jopat_rl.objectives.JOPATLoss` reads (see the module docstring). ``jopat_cfg`` is
    ``config.jopat_config()``, passed by a caller that has it already (the policy, every step)."""
    from jopat_rl.data.windows import WindowSpec, compute_window_tracks

    cfg = jopat_cfg if jopat_cfg is not None else config.jopat_config()
    cams = config.cameras
    n = len(config.observation_delta_indices)
    t0 = cfg.obs_history - 1  # the clip index of o_t
    clips = [_clip(batch, k, cfg.image_size, (n,) if i == 0 else (n, cfg.obs_history)) for i, k in enumerate(cams)]
    main = clips[0]
    b = main.shape[0]
    pad = batch.get(f"{cams[0]}_is_pad")
    pad = torch.zeros(b, n, dtype=torch.bool) if pad is None else pad.bool().cpu()
    # o_{t-1:t}: ending at o_t, the clip index t0 of a full clip, the last of a history-only one
    hists = [c[:, t0 + 1 - cfg.obs_history:t0 + 1] if c.shape[1] == n else c for c in clips]
    history = torch.stack(hists, 2) if cfg.num_views > 1 else hists[0]
    H, Fl, Hp = cfg.future_offset, cfg.latent_frames, cfg.track_horizon
    td = {
        K.PIXELS_HISTORY: history,
        K.FUTURE_PIXELS: main[:, t0 + H:t0 + H + Fl],
        K.FUTURE_MASK: ~pad[:, t0 + H:t0 + H + Fl].any(-1),
    }
    action = batch[ACTION]
    if action.ndim != 3 or action.shape[1] != cfg.action_horizon:
        raise ValueError(f"key {ACTION!r}: expected an action chunk [B, {cfg.action_horizon}, "
                         f"{cfg.action_dim}], got {list(action.shape)}")
    td[K.ACTION_CHUNK] = action.float()
    apad = batch.get(f"{ACTION}_is_pad")
    td[K.ACTION_MASK] = torch.ones(action.shape[:2], dtype=torch.bool) if apad is None else ~apad.bool()
    if cfg.has_track:
        spec = WindowSpec.from_config(cfg)
        frames = main.cpu()
        tracks = queries.expand(b, Hp, *queries.shape).clone()
        vis = torch.ones(b, Hp, queries.shape[0], dtype=torch.bool)
        tmask = torch.zeros(b, Hp, dtype=torch.bool)
        valid = (~pad[:, t0 + 1:t0 + 1 + Hp]).sum(-1)  # padding only ever follows the episode's last frame
        for i in range(b):
            if valid[i] == 0:  # o_t is the episode's last frame: no track target (masked)
                continue
            w = compute_window_tracks(frames[i, t0:t0 + 1 + int(valid[i])], tracker, queries, spec,
                                      anchors=torch.tensor([0]), episode=f"batch row {i}")
            tracks[i], vis[i], tmask[i] = w[K.TRACKS][0], w[K.VISIBILITY][0], w[K.TRACK_MASK][0]
        td.update({K.TRACKS: tracks, K.VISIBILITY: vis, K.TRACK_MASK: tmask})
    if cfg.state_dim > 0:
        state = batch[OBS_STATE]  # [B, D] or a clip: the full one (o_t at t0) or of the current step alone
        td[K.STATE] = (state if state.ndim == 2 else state[:, t0] if state.shape[1] == n else state[:, -1]).float()
    if cfg.task_conditioning != "none":
        td[K.TASK_INDEX] = _task_index(batch, cfg.task_names, b, main.device)
    device = action.device
    return TensorDict({k: v.to(device) for k, v in td.items()}, batch_size=[b])


class JOPATLeRobotPolicy(PreTrainedPolicy):
    """JOPAT world-action model behind LeRobot's policy interface (see the module docstring).

    Args:
        config: the :class:`JOPATLeRobotConfig` (its ``input_features`` / ``output_features`` set, as
            ``lerobot.policies.factory.make_policy`` does).
        dataset_meta: the ``LeRobotDatasetMetadata`` ``make_policy`` passes; a new policy follows it
            (:meth:`JOPATLeRobotConfig.follow_dataset`: the state and the tasks, as the recipes do).
        dataset_stats: LeRobot dataset statistics; ``action`` (and, with ``use_state``,
            ``observation.state``) ``min`` / ``max`` set the world model's normalisers. ``None`` when
            the weights (which hold them) are loaded afterwards.
    """

    config_class = JOPATLeRobotConfig
    name = "jopat"

    def __init__(self, config: JOPATLeRobotConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        if dataset_meta is not None and not config.pretrained_path:  # a new policy: follow the dataset
            config.follow_dataset(dataset_meta)
        config.validate_features()
        self.jopat_cfg = config.jopat_config()
        self.model = JOPATWorldModel(self.jopat_cfg)
        if dataset_stats is not None:
            self._set_stats(dataset_stats)
        self._tracker = None
        s, g = self.jopat_cfg.image_size, self.jopat_cfg.track_grid[0]
        self._queries = query_grid(s, s, g)  # the track targets' query points, the same every batch
        self.reset()

    def _set_stats(self, stats: dict) -> None:
        pairs = [(ACTION, self.model.action_norm)]
        if self.jopat_cfg.state_dim > 0:
            pairs.append((OBS_STATE, self.model.state_norm))
        for key, norm in pairs:
            s = stats.get(key) or {}
            if "min" not in s or "max" not in s:
                raise KeyError(f"dataset_stats[{key!r}] needs 'min' and 'max' (JOPAT's min/max normaliser); "
                               f"found {sorted(s)}")
            norm.set_stats(torch.as_tensor(s["min"]), torch.as_tensor(s["max"]))

    @property
    def tracker(self):
        """The point tracker of the training targets: the project's Lucas-Kanade tracker."""
        if self._tracker is None:
            from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

            self._tracker = LucasKanadeTracker()
        return self._tracker

    # --- training --------------------------------------------------------------------------------
    def get_optim_params(self) -> list:
        return [p for p in self.parameters() if p.requires_grad]  # the frozen target encoder excluded

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """The JOPAT loss (sum of the weighted ``loss_*`` terms) of a LeRobot batch, and its terms."""
        from jopat_rl.objectives.jopat_loss import JOPATLoss

        td = lerobot_batch_to_jopat(batch, self.config, self.tracker, self._queries, self.jopat_cfg)
        terms = JOPATLoss(self.model)(td)  # a light shell over self.model: not a registered submodule
        loss = sum(v for k, v in terms.items() if k.startswith("loss_"))
        return loss, {k: float(v.detach()) for k, v in terms.items()}

    # --- acting ----------------------------------------------------------------------------------
    def reset(self) -> None:
        """Clear the frame history and the planned chunk (LeRobot calls this at every episode start)."""
        self._frames = {k: deque(maxlen=self.jopat_cfg.obs_history) for k in self.config.cameras}
        self._carry: TensorDict | None = None  # the chunk executor's state: its counter and the cached chunk
        self.replans = 0  # how many chunks were sampled since the last reset

    def _history(self, batch: dict, push: bool) -> Tensor:
        """``pixels_history`` uint8 ``[B, T, (V,) 3, S, S]`` from the current frames and the kept ones."""
        cfg = self.jopat_cfg
        views = []
        for k in self.config.cameras:
            if k not in batch:
                raise KeyError(f"key {k!r} is missing from the observation; it has {sorted(batch)}")
            frame = _to_uint8(batch[k], cfg.image_size, k)
            if frame.ndim == 5:  # a clip given whole: its last obs_history frames
                views.append(frame[:, -cfg.obs_history:])
                continue
            kept = list(self._frames[k]) if push else list(self._frames[k])[1:]
            kept.append(frame)
            if push:
                self._frames[k].append(frame)
            kept = [kept[0]] * (cfg.obs_history - len(kept)) + kept  # padding="same" at the episode start
            views.append(torch.stack(kept[-cfg.obs_history:], 1))
        return torch.stack(views, 2) if cfg.num_views > 1 else views[0]

    def _observation(self, batch: dict, history: Tensor) -> TensorDict:
        """The TorchRL policy's input: ``pixels_history`` (+ ``state``, ``task_index``) of this step."""
        cfg = self.jopat_cfg
        obs = {K.PIXELS_HISTORY: history}
        if cfg.state_dim > 0:
            state = batch[OBS_STATE].float()
            obs[K.STATE] = state[:, -1] if state.ndim == 3 else state
        if cfg.task_conditioning != "none":
            obs[K.TASK_INDEX] = _task_index(batch, cfg.task_names, history.shape[0], history.device)
        return TensorDict(obs, batch_size=[history.shape[0]])

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The sampled chunk ``[B, K, A]`` (raw action units) for the current observation; the
        frame history is read, not advanced."""
        from jopat_rl.modules.policy import JOPATActor

        td = self._observation(batch, self._history(batch, push=False))
        self.replans += 1
        return JOPATActor(self.model)(td).get(K.ACTION_CHUNK)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The next action ``[B, A]``: from the planned chunk, or from a new chunk every ``executed_prefix``
        steps, through the TorchRL policy's receding-horizon wrapper (:func:`~jopat_rl.modules.make_jopat_policy`,
        torchrl's ``MultiStepActorWrapper``) on this module's model; its state is carried from call to call."""
        from jopat_rl.modules.policy import make_jopat_policy

        policy = make_jopat_policy(self.model)  # a light shell over self.model: not a registered submodule
        history = self._history(batch, push=True)
        td = self._observation(batch, history)
        td.set(policy.init_key, torch.full((td.shape[0], 1), self._carry is None, device=history.device))
        if self._carry is not None:
            td.update(self._carry)
        td = policy(td)
        self.replans += int(policy.actor.last_output is not None)
        self._carry = td.select(policy.counter_key, *policy.chunk_keys)
        return td.get(policy.action_keys[0])

    # --- files -----------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs):
        """LeRobot's ``from_pretrained``, but a local path that does not exist is refused at once,
        offline, instead of being sent to the hub as a repo id (see :func:`refuse_missing_local_path`)."""
        refuse_missing_local_path(pretrained_name_or_path)
        return super().from_pretrained(pretrained_name_or_path, *args, **kwargs)

    def _save_pretrained(self, save_directory: Path) -> None:
        from safetensors.torch import save

        from jopat_rl.atomic import atomic_write

        self.config._save_pretrained(save_directory)
        state = {_PREFIX + k: v.detach().contiguous().cpu() for k, v in self.model.trainable_state_dict().items()}
        with atomic_write(Path(save_directory) / "model.safetensors") as f:
            f.write(save(state, metadata={"format": "pt"}))

    @classmethod
    def _load_as_safetensor(cls, model: JOPATLeRobotPolicy, model_file: str, map_location: str, strict: bool) -> JOPATLeRobotPolicy:
        from safetensors.torch import load_file

        from jopat_rl.checkpoint_io import load_state_strictly

        state = load_file(model_file, device="cpu")
        foreign = sorted(k for k in state if not k.startswith(_PREFIX))
        if foreign:
            raise ValueError(f"{model_file}: keys {foreign[:5]} are not JOPAT world-model weights "
                             f"(expected keys starting with {_PREFIX!r}); nothing was loaded")
        inner = {k[len(_PREFIX):]: v for k, v in state.items()}
        load_state_strictly(model.model, inner, os.fspath(model_file), ignore_prefix=FROZEN_PREFIX)
        return model.to(map_location)

"""JOPAT training windows: index arithmetic, per-anchor tracks and sample assembly.

For an episode of ``T`` frames ``o_0..o_{T-1}`` and actions ``a_0..a_{T-1}`` (``a_t`` is taken at
``o_t``), the sample anchored at step ``t`` holds (paper Sec. 3.1-3.2, paper values ``H=16``,
``H_p=K=19``)::

    pixels_history = o[clamp(t-1, 0)], o[t]                  # o_{t-1:t}; t=0 repeats o_0
    future_pixels  = o[min(t+H, T-1)], o[min(t+H+1, T-1)]    # o_{t+H:t+H+1}
    future_mask    = t+H+1 <= T-1
    tracks[k]      = track of the grid queried on o_t, at frame min(t+1+k, T-1),  k = 0..H_p-1
    track_mask[k]  = t+1+k <= T-1
    action_chunk[k]= a[min(t+k, T-1)],  action_mask[k] = t+k <= T-1,           k = 0..K-1

    state          = s[t]                                    # proprioception at the anchor (if the episode has it)

With several cameras (the episode's ``views`` ``[T, V, 3, H, W]``, view 0 = ``pixels``) the history
holds every view, ``pixels_history [2, V, 3, H, W]``; the future frames and the tracks stay
view 0's (the tracked camera).

Padding repeats the last frame / track step / action and sets the mask False. Anchors are
``t = 0..T-2`` (every step with at least one future frame, so every sample has a track target);
``WindowSpec.from_config(cfg, complete_only=True)`` keeps only ``t = 0..T-1-span`` with
``span = max(H+1, H_p, K-1)`` (= 19 for the paper), i.e. windows with no padding at all. An
episode with no anchor is "shorter than a window": :class:`ShortEpisodeError` names it, or it
is skipped with a logged warning (``on_short="skip"``).

The window sizes are the model's: build the spec with :meth:`WindowSpec.from_config` from the
:class:`~jopat_rl.JOPATConfig` being trained. ``WindowSpec`` has no size defaults and every
function here takes the spec explicitly, so ``JOPATConfig(future_offset=32)`` trains on
``o_{t+32:t+33}``, and :class:`~jopat_rl.objectives.JOPATLoss` refuses windows whose shapes
disagree with its config.

torchrl does the windowing where it fits: :class:`~torchrl.envs.transforms.CatFrames`
(``padding="same"``) builds the history indices and
:class:`~torchrl.envs.transforms.ActionChunkTransform` the forward-looking action and
future-frame indices with their pad masks; both run on an integer frame-index tensor, so
frames are gathered once and never copied per window. Tracks are JOPAT-specific: each anchor
re-queries the grid on its own reference frame ``o_t``, which no sliding-window transform does,
so :func:`compute_window_tracks` runs the tracker once per anchor.

Example:
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.data.windows import WindowSpec, window_indices
    >>> spec = WindowSpec.from_config(JOPATConfig.paper_architecture())
    >>> spec
    WindowSpec(history=2, future_offset=16, future_frames=2, track_horizon=19, action_horizon=19, complete_only=False)
    >>> idx = window_indices(20, spec)
    >>> idx["history_index"][0].tolist(), idx["future_index"][0].tolist(), bool(idx["future_mask"][2])
    ([0, 0], [16, 17], True)
    >>> idx["future_mask"][3].item(), idx["track_mask"][0].all().item(), idx["track_index"][18, -1].item()
    (False, True, 19)
"""
from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDict

from jopat_rl import keys as K
from jopat_rl.validation import check_shape

__all__ = ["WindowSpec", "ShortEpisodeError", "anchor_steps", "window_indices",
           "compute_window_tracks", "build_window_samples"]

log = logging.getLogger(__name__)


class ShortEpisodeError(ValueError):
    """An episode has no valid anchor step under the given :class:`WindowSpec`."""


@dataclass(frozen=True)
class WindowSpec:
    """Window sizes. ``future_offset`` = H, ``track_horizon`` = H_p, ``action_horizon`` = K.

    There are no size defaults: a spec written by hand could silently disagree with the model
    it feeds. Build it from the model config with :meth:`from_config`.
    """

    history: int
    future_offset: int
    future_frames: int
    track_horizon: int
    action_horizon: int
    complete_only: bool = False

    def __post_init__(self):
        for name in ("history", "future_offset", "future_frames", "track_horizon", "action_horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"WindowSpec.{name}={v!r} must be an integer >= 1")

    @property
    def span(self) -> int:
        """Frames after ``t`` a complete window reaches: ``max(H + F - 1, H_p, K - 1)``."""
        return max(self.future_offset + self.future_frames - 1, self.track_horizon, self.action_horizon - 1)

    @classmethod
    def from_config(cls, cfg, complete_only: bool = False) -> WindowSpec:
        """The windows a :class:`~jopat_rl.JOPATConfig` trains on: ``obs_history``, ``future_offset`` (H),
        ``latent_frames``, ``track_horizon`` (H_p) and ``action_horizon`` (K) come from the config."""
        return cls(history=cfg.obs_history, future_offset=cfg.future_offset, future_frames=cfg.latent_frames,
                   track_horizon=cfg.track_horizon, action_horizon=cfg.action_horizon, complete_only=complete_only)

    def check_config(self, cfg, where: str = "windows") -> None:
        """Raise ``ValueError`` unless this spec is the one :meth:`from_config` gives for ``cfg``.

        Shapes alone cannot tell ``future_offset=8`` windows from ``16`` ones: a loss (or a recipe)
        that knows the spec its data was cut with checks it here, naming every field that differs.
        """
        want = WindowSpec.from_config(cfg, complete_only=self.complete_only)
        diff = [f"{name}: built with {getattr(self, name)}, the config has {getattr(want, name)}"
                for name in ("history", "future_offset", "future_frames", "track_horizon", "action_horizon")
                if getattr(self, name) != getattr(want, name)]
        if diff:
            raise ValueError(f"{where} were built for another JOPATConfig ({'; '.join(diff)}); rebuild them with "
                             f"WindowSpec.from_config(cfg) of the model's config")


def anchor_steps(num_frames: int, spec: WindowSpec, episode: str | int = "?") -> torch.Tensor:
    """Anchor steps ``t`` of an episode of ``num_frames`` frames (see module docstring)."""
    last = num_frames - 1 - (spec.span if spec.complete_only else 1)
    if last < 0:
        need = spec.span + 1 if spec.complete_only else 2
        raise ShortEpisodeError(f"episode {episode}: {num_frames} frames, a window needs at least {need} "
                                f"(complete_only={spec.complete_only})")
    return torch.arange(last + 1)


def _done_td(index: torch.Tensor) -> TensorDict:
    T = index.shape[0]
    done = torch.zeros(1, T, 1, dtype=torch.bool)
    done[0, -1] = True
    return TensorDict({"i": index.view(1, T, 1), ("next", "done"): done}, [1, T]).refine_names(None, "time")


def window_indices(num_frames: int, spec: WindowSpec, anchors: torch.Tensor | None = None,
                   episode: str | int = "?") -> TensorDict:
    """Per-anchor frame/action indices and masks, as a TensorDict of batch ``[n_anchors]``.

    Keys: ``step`` ``[n]``, ``history_index`` ``[n, history]``, ``future_index`` ``[n, F]``, ``future_mask``
    ``[n]``, ``track_index`` ``[n, H_p]``, ``track_mask``, ``action_index`` ``[n, K]``, ``action_mask``.
    """
    from torchrl.envs.transforms import ActionChunkTransform, CatFrames

    if anchors is None:
        anchors = anchor_steps(num_frames, spec, episode)
    frame = torch.arange(num_frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hist = CatFrames(N=spec.history, dim=-1, in_keys=["i"], out_keys=["h"], padding="same")(_done_td(frame))
        ahead = max(spec.future_offset + spec.future_frames, spec.track_horizon + 1, spec.action_horizon)
        fwd = ActionChunkTransform(ahead, action_key="i", chunk_key="f", pad_key="p")(_done_td(frame))
    h = hist["h"][0][anchors]  # [n, history]
    f, pad = fwd["f"][0, :, :, 0][anchors], fwd["p"][0][anchors]  # [n, ahead]: index t+j, pad where t+j > T-1
    H, F, Hp, Ka = spec.future_offset, spec.future_frames, spec.track_horizon, spec.action_horizon
    return TensorDict({
        "step": anchors.clone(),
        "history_index": h,
        "future_index": f[:, H:H + F], "future_mask": ~pad[:, H:H + F].any(-1),
        "track_index": f[:, 1:1 + Hp], "track_mask": ~pad[:, 1:1 + Hp],
        "action_index": f[:, :Ka], "action_mask": ~pad[:, :Ka],
    }, [len(anchors)])


def compute_window_tracks(frames, tracker: Callable, queries: torch.Tensor, spec: WindowSpec,
                          anchors: torch.Tensor | None = None, episode: str | int = "?",
                          progress: Callable[[int], None] | None = None, batched: bool = False) -> TensorDict:
    """The tracks of every anchor ``t``'s window ``frames[t : t+H_p+1]``.

    ``frames`` is anything sliceable along time that the tracker accepts (uint8 ``[T, 3, H, W]``
    for image trackers, a list of ``SimFrame`` for the simulator tracker). Returns a TensorDict
    ``[n]`` with ``tracks`` ``[n, H_p, N, 2]``, ``visibility`` ``[n, H_p, N]``, ``track_mask`` ``[n, H_p]``
    and ``step`` ``[n]``; steps past the episode end repeat the last tracked step. One
    ``tracker(window, queries)`` call per anchor, or, with ``batched=True`` and a tracker that has
    ``track_windows`` (CoTracker3: one model call covers many anchors), one call for all of them:
    the same TensorDict either way.
    """
    T = len(frames)
    if anchors is None:
        anchors = anchor_steps(T, spec, episode)
    if batched and hasattr(tracker, "track_windows"):
        return _batched_window_tracks(frames, tracker, queries, spec, anchors, episode)
    Hp = spec.track_horizon
    n, N = len(anchors), queries.shape[0]
    tracks = torch.empty(n, Hp, N, 2)
    vis = torch.empty(n, Hp, N, dtype=torch.bool)
    mask = torch.empty(n, Hp, dtype=torch.bool)
    for i, t in enumerate(anchors.tolist()):
        end = min(t + Hp + 1, T)
        res = tracker(frames[t:end], queries)
        valid = end - t - 1
        if valid < 1:
            raise ShortEpisodeError(f"episode {episode}: anchor {t} has no future frame (T={T})")
        tracks[i, :valid], vis[i, :valid] = res.tracks[1:], res.visibility[1:]
        tracks[i, valid:], vis[i, valid:] = res.tracks[-1], res.visibility[-1]
        mask[i] = torch.arange(Hp) < valid
        if progress is not None:
            progress(1)
    return TensorDict({K.TRACKS: tracks, K.VISIBILITY: vis, K.TRACK_MASK: mask, "step": anchors.clone()}, [n])


def _batched_window_tracks(frames, tracker, queries, spec: WindowSpec, anchors, episode) -> TensorDict:
    """:func:`compute_window_tracks` through ``tracker.track_windows`` (reference frame included)."""
    T, Hp = len(frames), spec.track_horizon
    res = tracker.track_windows(frames, queries, anchors, Hp)  # [n, Hp + 1, N, 2] incl. the reference frame
    n, N = len(anchors), queries.shape[0]
    if tuple(res.tracks.shape) != (n, Hp + 1, N, 2) or tuple(res.visibility.shape) != (n, Hp + 1, N):
        raise ValueError(f"{tracker.name}.track_windows: expected tracks [{n}, {Hp + 1}, {N}, 2] and visibility "
                         f"[{n}, {Hp + 1}, {N}], got {tuple(res.tracks.shape)} and {tuple(res.visibility.shape)}")
    valid = (T - 1 - anchors).clamp(max=Hp)  # tracked future steps per anchor
    if (valid < 1).any():
        raise ShortEpisodeError(f"episode {episode}: an anchor has no future frame (T={T})")
    steps = torch.arange(1, Hp + 1)
    src = torch.minimum(steps[None], valid[:, None])  # steps past the end repeat the last tracked one
    idx = src[:, :, None].expand(n, Hp, N)
    tracks = res.tracks.gather(1, idx[..., None].expand(n, Hp, N, 2))
    vis = res.visibility.gather(1, idx)
    mask = steps[None] <= valid[:, None]
    return TensorDict({K.TRACKS: tracks, K.VISIBILITY: vis, K.TRACK_MASK: mask, "step": anchors.clone()}, [n])


def _frame_keys(px: torch.Tensor, views: torch.Tensor | None, idx: TensorDict, frames: str, frame_offset,
                episode_id, pixels_key: str, views_key: str) -> dict:
    """The windows' frames (``frames="pixels"``) or frame-store indices (``"index"``), every view's history."""
    T = px.shape[0]
    if views is not None:
        check_shape(views_key, views, (T, None, 3, px.shape[-2], px.shape[-1]), 0, dtype=torch.uint8,
                    where=f"episode {episode_id} {views_key}")
        if not torch.equal(views[:, 0], px):
            raise ValueError(f"episode {episode_id}: {views_key}[:, 0] must be {pixels_key} (view 0 is the tracked camera)")
    offsets = torch.as_tensor(frame_offset).reshape(-1)
    n_views = 1 if views is None else views.shape[1]
    if frames == "index" and len(offsets) != n_views:
        raise ValueError(f"episode {episode_id}: frame_offset: expected one offset per view ({n_views}), "
                         f"got {offsets.tolist()}")
    if frames == "pixels":
        return {K.PIXELS_HISTORY: px[idx["history_index"]] if views is None else views[idx["history_index"]],
                K.FUTURE_PIXELS: px[idx["future_index"]]}
    if frames == "index":
        hist = idx["history_index"]
        return {K.PIXELS_HISTORY + "_index": hist + offsets[0] if views is None else hist[..., None] + offsets,
                K.FUTURE_PIXELS + "_index": idx["future_index"] + offsets[0]}
    raise ValueError(f"frames: expected 'pixels' or 'index', got {frames!r}")


def _track_keys(window_tracks: TensorDict, idx: TensorDict, spec: WindowSpec, episode_id) -> dict:
    """The windows' tracks, visibility and track mask, checked against the window arithmetic."""
    n = idx.batch_size[0]
    if window_tracks.batch_size[0] != n or not torch.equal(window_tracks["step"], idx["step"]):
        raise ValueError(f"episode {episode_id}: window_tracks step: expected anchors {idx['step'].tolist()[:5]}... "
                         f"(n={n}), got n={window_tracks.batch_size[0]}")
    check_shape(K.TRACKS, window_tracks[K.TRACKS], (n, spec.track_horizon, None, 2), 0,
                where=f"episode {episode_id} {K.TRACKS}")
    if not torch.equal(window_tracks[K.TRACK_MASK], idx["track_mask"]):
        raise ValueError(f"episode {episode_id}: cached track_mask disagrees with the window arithmetic")
    return {k: window_tracks[k] for k in (K.TRACKS, K.VISIBILITY, K.TRACK_MASK)}


def build_window_samples(episode: TensorDict, window_tracks: TensorDict | None, spec: WindowSpec,
                         *, action_dim: int | None = None, frames: str = "pixels", frame_offset: int = 0,
                         episode_id: int | str = "?", on_short: str = "raise",
                         pixels_key: str = K.PIXELS, action_key: str = K.ACTION,
                         task_index: int | None = None, state_key: str = K.STATE,
                         views_key: str = K.VIEWS) -> TensorDict | None:
    """Assemble the training samples of one episode (keys of :mod:`jopat_rl.keys`).

    Args:
        episode: TensorDict ``[T]`` with ``pixels`` uint8 ``[T, 3, H, W]`` and, for demonstrations,
            ``action`` ``[T, A]``. Without ``action`` the samples are action-free: ``action_chunk``
            is zeros ``[K, action_dim]``, ``action_mask`` all False and ``is_action_free`` True.
        window_tracks: output of :func:`compute_window_tracks` (e.g. read from the track cache);
            its ``step`` must equal the anchors. ``None`` omits the track keys.
        frames: ``"pixels"`` stores ``pixels_history``/``future_pixels``; ``"index"`` stores
            ``pixels_history_index``/``future_pixels_index`` (+ ``frame_offset``) for a frame store
            (see :mod:`jopat_rl.data.buffers`). With ``views`` in the episode, ``frame_offset`` is
            one store offset per view (view 0's = the ``pixels`` offset) and the history index is
            ``[n, T, V]``.
        on_short: ``"raise"`` (:class:`ShortEpisodeError`) or ``"skip"`` (log, return ``None``).
        task_index: the episode's index into ``JOPATConfig.task_names``, stored as ``task_index``
            (long) on every sample for a task-conditioned model; ``None`` stores nothing.
        state_key: the episode's proprioception ``[T, S]``; when present, ``state`` ``[n, S]`` (float)
            is its row at each anchor ``t``, what the policy sees at ``o_t``.
        views_key: the episode's frames of every camera ``[T, V, 3, H, W]`` (optional).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from jopat_rl import JOPATConfig
        >>> spec = WindowSpec.from_config(JOPATConfig.tiny())
        >>> ep = TensorDict({"pixels": torch.zeros(30, 3, 8, 8, dtype=torch.uint8),
        ...                  "action": torch.randn(30, 4)}, [30])
        >>> s = build_window_samples(ep, None, spec)
        >>> s.batch_size, s["pixels_history"].shape, s["action_chunk"].shape
        (torch.Size([29]), torch.Size([29, 2, 3, 8, 8]), torch.Size([29, 19, 4]))
    """
    if pixels_key not in episode.keys():
        raise KeyError(f"episode {episode_id}: missing key {pixels_key!r}; has {sorted(map(str, episode.keys()))}")
    px = episode.get(pixels_key)
    check_shape(pixels_key, px, (None, 3, None, None), 0, dtype=torch.uint8, where=f"episode {episode_id} {pixels_key}")
    T = px.shape[0]
    try:
        idx = window_indices(T, spec, episode=episode_id)
    except ShortEpisodeError as e:
        if on_short == "skip":
            log.warning("skipping %s", e)
            return None
        raise
    n = idx.batch_size[0]
    if not bool(idx["future_mask"].any()):
        warnings.warn(f"episode {episode_id}: {T} frames, but future_offset={spec.future_offset} (with "
                      f"future_frames={spec.future_frames}) reaches past its end from every anchor: none of its {n} "
                      f"windows has a future frame, so it adds no latent target", stacklevel=2)
    has_action = action_key in episode.keys()
    out = {K.FUTURE_MASK: idx["future_mask"], K.ACTION_MASK: idx["action_mask"] & has_action,
           K.IS_ACTION_FREE: torch.full((n,), not has_action), "step": idx["step"],
           "episode": torch.full((n,), int(episode_id) if str(episode_id).isdigit() else -1)}
    if task_index is not None:
        out[K.TASK_INDEX] = torch.full((n,), int(task_index), dtype=torch.long)
    if state_key in episode.keys():
        st = episode.get(state_key)
        check_shape(state_key, st, (T, None), 0, where=f"episode {episode_id} {state_key}")
        out[K.STATE] = st[idx["step"]].float()
    views = episode.get(views_key) if views_key in episode.keys() else None
    out.update(_frame_keys(px, views, idx, frames, frame_offset, episode_id, pixels_key, views_key))
    if has_action:
        act = episode.get(action_key)
        check_shape(action_key, act, (T, action_dim), 0, where=f"episode {episode_id} {action_key}")
        out[K.ACTION_CHUNK] = act[idx["action_index"]].float()
    else:
        if action_dim is None:
            raise ValueError(f"episode {episode_id}: action-free episode needs action_dim for the zero action_chunk")
        out[K.ACTION_CHUNK] = torch.zeros(n, spec.action_horizon, action_dim)
    if window_tracks is not None:
        out.update(_track_keys(window_tracks, idx, spec, episode_id))
    return TensorDict(out, [n])

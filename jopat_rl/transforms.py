"""The env-side TorchRL transforms the JOPAT policy expects, shared by every env and the policy.

* :func:`frame_history` - torchrl ``CatFrames`` writing ``"pixels_history"`` ``uint8 [N, 3, H, W]``
  (``dim=-4``), the ``o_{t-1:t}`` the JOPAT policy conditions on; with several cameras
  (``JOPATConfig.num_views = V > 1``) it stacks the env's ``"views"`` ``[V, 3, H, W]`` into
  ``[N, V, 3, H, W]`` (``dim=-5``: the time axis, before the view axis), the training layout;
* :class:`ViewCheck` - refuses, when the env's specs are first read (before any episode), an env whose
  cameras do not match the model's ``num_views``;
* :func:`make_policy_transforms` - ``InitTracker`` (the replanning counter of the receding-horizon
  policy) plus :func:`frame_history` (plus :class:`ViewCheck`, given a ``JOPATConfig``);
* :func:`with_policy_transforms` - appends them to an env (reusing an ``InitTracker`` it already has);
* :class:`TaskIndex` - the constant ``"task_index"`` of the env's task, which a task-conditioned
  policy (``JOPATConfig.task_conditioning != "none"``) reads; both functions add it when given
  ``task`` and a config with ``task_names``.

They live apart from both the model (``jopat_rl.modules``) and the simulators (``jopat_rl.envs``),
so the model never imports an env and every env builds its history with the same code.

Example:
    >>> t = frame_history(2)
    >>> cat = t[1]; cat.N, cat.dim, cat.out_keys
    (2, -4, ['pixels_history'])
    >>> [type(x).__name__ for x in make_policy_transforms(2)]
    ['InitTracker', 'Compose']
    >>> frame_history(2, in_key="views", frame_ndim=4)[1].dim  # [V, 3, H, W] frames: time is dim -5
    -5
"""

from __future__ import annotations

import torch
from torchrl.data import Unbounded
from torchrl.envs import (
    CatFrames,
    Compose,
    EnvBase,
    ExcludeTransform,
    InitTracker,
    Transform,
    TransformedEnv,
    UnsqueezeTransform,
)

from jopat_rl.keys import PIXELS, PIXELS_HISTORY, TASK_INDEX, VIEWS

__all__ = ["frame_history", "make_policy_transforms", "with_policy_transforms", "attach_policy_transforms", "TaskIndex",
           "task_transforms", "ViewCheck", "check_num_views", "history_keys"]


_FRAME_TMP = "_jopat_frame"


def frame_history(n: int = 2, in_key=PIXELS, out_key=PIXELS_HISTORY, frame_ndim: int = 3) -> Compose:
    """Stack the last ``n`` frames of ``in_key`` (``[3, H, W]``) into ``out_key`` (``[n, 3, H, W]``).

    The frame gets a leading frame axis (``UnsqueezeTransform(dim=-4)``) and torchrl
    ``CatFrames(N=n, dim=-4, padding="same")`` concatenates along it, so the first frame
    of an episode is repeated (``o_{-1} = o_0``, the window convention of the training data).
    ``in_key`` itself is kept. ``frame_ndim=4`` is for stacked cameras (``"views"`` ``[V, 3, H, W]``):
    the time axis goes before the view axis (``dim=-5``), giving ``[n, V, 3, H, W]``.
    """
    if n < 2:
        raise ValueError(f"frame history needs n >= 2, got {n}")
    dim = -(int(frame_ndim) + 1)
    return Compose(
        UnsqueezeTransform(dim=dim, in_keys=[in_key], out_keys=[_FRAME_TMP]),
        CatFrames(N=n, dim=dim, in_keys=[_FRAME_TMP], out_keys=[out_key], padding="same"),
        ExcludeTransform(_FRAME_TMP),
    )


def _num_views(history) -> int:
    """The cameras a config (``JOPATConfig.num_views``) expects; a bare frame count means one."""
    return int(getattr(history, "num_views", 1))


def history_keys(history=1, pixels_key=PIXELS, views_key=VIEWS) -> tuple[str, int]:
    """``(in_key, frame_ndim)`` of the frame history: ``(pixels_key, 3)`` for one camera,
    ``(views_key, 4)`` for a config with ``num_views > 1`` (``"views"`` ``[V, 3, H, W]``)."""
    return (views_key, 4) if _num_views(history) > 1 else (pixels_key, 3)


def _env_cameras(env) -> list | None:
    """The camera names an env renders, when it says (``cameras``; torchrl's ``LiberoEnv``: ``camera`` and
    ``wrist_camera``), for the error messages of :class:`ViewCheck`."""
    for e in (env, getattr(env, "base_env", None)):
        if e is None:
            continue
        cams = getattr(e, "cameras", None)
        if cams:
            return list(cams)
        if getattr(e, "camera", None) is not None:
            return [e.camera] + ([e.wrist_camera] if getattr(e, "wrist_camera", None) else [])
    return None


class ViewCheck(Transform):
    """Refuses an env whose cameras do not match the model's ``num_views``, when its observation spec is
    first computed (``TransformedEnv`` construction with a spec access, ``check_env_specs``, a collector, a
    rollout: before any episode). One view: the env must not emit ``"views"`` with several cameras (the
    model would silently see only the first). ``V > 1``: the env must emit ``"views"`` ``[V, 3, H, W]``.
    Changes nothing else (no tensors touched). torchrl has no spec assertion transform, hence this one.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> env = TransformedEnv(ContinuousActionVecMockEnv(), ViewCheck(2))
        >>> env.observation_spec  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: the model has num_views=2 (pixels_history [T, 2, 3, H, W]) but the env's cameras are 1 camera(s)...
    """

    def __init__(self, num_views: int, views_key=VIEWS, pixels_key=PIXELS):
        super().__init__(in_keys=[], out_keys=[])
        self.num_views, self.views_key, self.pixels_key = int(num_views), views_key, pixels_key

    def _call(self, next_tensordict):
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        cams = _env_cameras(self.parent) if self.parent is not None else None
        spec = observation_spec[self.views_key] if self.views_key in observation_spec.keys() else None
        found = 1 if spec is None else int(spec.shape[-4])
        if cams is None or len(cams) != found:
            cams = f"{found} camera(s) (" + (f"no {self.views_key!r} key" if spec is None
                                             else f"{self.views_key!r} {list(spec.shape)}") + ")"
        check_num_views(self.num_views, cams, found=found)
        return observation_spec


def check_num_views(num_views, cameras, found: int | None = None) -> None:
    """Refuse, with an error naming both, a model with ``num_views`` (an int or a ``JOPATConfig``) in an env
    with ``cameras`` (their names, or a description of ``found`` cameras); ``V`` cameras serve a
    ``num_views = V`` model only."""
    v = _num_views(num_views) if not isinstance(num_views, int) else int(num_views)
    found = len(cameras) if found is None else int(found)
    if found == v:
        return
    layout = "[T, 3, H, W]" if v == 1 else f"[T, {v}, 3, H, W]"
    cams = cameras if isinstance(cameras, str) else list(cameras)
    raise ValueError(f"the model has num_views={v} (pixels_history {layout}) but the env's cameras are {cams}: "
                     f"build the env with {v} camera(s), e.g. make_libero_env(..., config=cfg) or "
                     "make_metaworld_env(..., cameras=[...]), or evaluate a model trained on these cameras")


def _history(history) -> int:
    """``history`` is a frame count or a config with ``obs_history`` (``JOPATConfig``)."""
    return int(getattr(history, "obs_history", history))


class TaskIndex(Transform):
    """Writes the constant ``task_index`` (int64, the env's batch shape) at every reset and step.

    A task-conditioned policy reads the index of its task in ``JOPATConfig.task_names``; an env
    knows its task by name only. torchrl has no transform for a constant entry, hence this one.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> env = TransformedEnv(ContinuousActionVecMockEnv(), TaskIndex(3))
        >>> env.reset()["task_index"].item(), env.rollout(2)["next", "task_index"].tolist()
        (3, [3, 3])
    """

    def __init__(self, index: int, out_key=TASK_INDEX):
        super().__init__(in_keys=[], out_keys=[out_key])
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ValueError(f"TaskIndex: index must be an integer >= 0, got {index!r}")
        self.index = index

    def _call(self, next_tensordict):
        value = torch.full(next_tensordict.batch_size, self.index, dtype=torch.long, device=next_tensordict.device)
        next_tensordict.set(self.out_keys[0], value)
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.out_keys[0]] = Unbounded(observation_spec.shape, dtype=torch.long,
                                                       device=observation_spec.device)
        return observation_spec


def task_transforms(config, task: str | None) -> list[Transform]:
    """``[TaskIndex(index of task)]`` for a task-conditioned config and a task name, else ``[]``."""
    if task is None or getattr(config, "task_conditioning", "none") == "none":
        return []
    names = list(config.task_names)
    if task not in names:
        raise KeyError(f"task {task!r} is not in the model's task_names {names}")
    return [TaskIndex(names.index(task))]


def _view_transforms(history, pixels_key, out_key, stacked: bool = False) -> list[Transform]:
    """[:class:`ViewCheck`] (given a ``JOPATConfig``) + the frame history of the config's camera count
    (``stacked``: of the env's ``"views"``, for a bare frame count and a several-camera env)."""
    in_key, ndim = history_keys(history, pixels_key)
    if stacked and not hasattr(history, "num_views"):
        in_key, ndim = VIEWS, 4
    check = [ViewCheck(_num_views(history), pixels_key=pixels_key)] if hasattr(history, "num_views") else []
    return [*check, frame_history(_history(history), in_key, out_key, frame_ndim=ndim)]


def make_policy_transforms(history=2, pixels_key=PIXELS, out_key=PIXELS_HISTORY, task: str | None = None) -> Compose:
    """``InitTracker`` + the ``history``-frame ``out_key`` (``history``: an int or a ``JOPATConfig``),
    + :class:`TaskIndex` of ``task`` when ``history`` is a task-conditioned ``JOPATConfig``.
    A ``JOPATConfig`` with ``num_views = V > 1`` stacks the env's ``"views"`` (``[T, V, 3, H, W]``), and
    :class:`ViewCheck` refuses an env with another number of cameras."""
    return Compose(InitTracker(), *_view_transforms(history, pixels_key, out_key), *task_transforms(history, task))


def attach_policy_transforms(env: EnvBase, config=None, frame_history: int = 0) -> EnvBase:
    """The env builders' last step (:func:`~jopat_rl.envs.metaworld.make_metaworld_env`,
    :func:`~jopat_rl.envs.libero.make_libero_env`): the policy transforms of ``config`` (a ``JOPATConfig``: its
    cameras, and a ``frame_history``-frame history that must be its ``obs_history``) or of a bare
    ``frame_history``; ``config`` with ``frame_history=0`` adds only its :class:`ViewCheck`. The observation spec
    is read here, so a wrong camera count is refused now, before any episode; on that error (or a
    ``frame_history`` other than ``config.obs_history``) the env is closed. Neither given: ``env`` unchanged."""
    if config is None and not frame_history:
        return env
    try:
        if config is not None and frame_history and int(frame_history) != config.obs_history:
            raise ValueError(f"frame_history={frame_history} but the model's obs_history is {config.obs_history}")
        if frame_history:
            env = with_policy_transforms(env, config if config is not None else frame_history)
        else:
            if not isinstance(env, TransformedEnv):
                env = TransformedEnv(env)
            env.append_transform(ViewCheck(_num_views(config)))
        env.observation_spec  # noqa: B018 - runs the ViewCheck now
    except ValueError:
        env.close()
        raise
    return env


def with_policy_transforms(env: EnvBase, history=2, pixels_key=PIXELS, out_key=PIXELS_HISTORY,
                           task: str | None = None) -> TransformedEnv:
    """Append :func:`make_policy_transforms` to ``env``; an ``InitTracker`` it already has is kept, not doubled.
    With a bare frame count, an env that emits ``"views"`` (several cameras) gets the history of all its
    views, ``[N, V, 3, H, W]``; with a ``JOPATConfig`` the config decides, and :class:`ViewCheck` checks."""
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    if not any(isinstance(t, InitTracker) for t in env.transform):
        env.append_transform(InitTracker())
    stacked = VIEWS in env.observation_spec.keys()
    for t in _view_transforms(history, pixels_key, out_key, stacked):
        env.append_transform(t)
    for t in task_transforms(history, task):
        env.append_transform(t)
    return env

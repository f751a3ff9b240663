"""The env-side TorchRL transforms the JOPAT policy expects, shared by every env and the policy.

* :func:`frame_history` - torchrl ``CatFrames`` writing ``"pixels_history"`` ``uint8 [N, 3, H, W]``
  (``dim=-4``), the ``o_{t-1:t}`` the JOPAT policy conditions on;
* :func:`make_policy_transforms` - ``InitTracker`` (the replanning counter of the receding-horizon
  policy) plus :func:`frame_history`;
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

from jopat_rl.keys import PIXELS, PIXELS_HISTORY, TASK_INDEX

__all__ = ["frame_history", "make_policy_transforms", "with_policy_transforms", "TaskIndex", "task_transforms"]


_FRAME_TMP = "_jopat_frame"


def frame_history(n: int = 2, in_key=PIXELS, out_key=PIXELS_HISTORY) -> Compose:
    """Stack the last ``n`` frames of ``in_key`` (``[3, H, W]``) into ``out_key`` (``[n, 3, H, W]``).

    The frame gets a leading frame axis (``UnsqueezeTransform(dim=-4)``) and torchrl
    ``CatFrames(N=n, dim=-4, padding="same")`` concatenates along it, so the first frame
    of an episode is repeated (``o_{-1} = o_0``, the window convention of the training data).
    ``in_key`` itself is kept.
    """
    if n < 2:
        raise ValueError(f"frame history needs n >= 2, got {n}")
    return Compose(
        UnsqueezeTransform(dim=-4, in_keys=[in_key], out_keys=[_FRAME_TMP]),
        CatFrames(N=n, dim=-4, in_keys=[_FRAME_TMP], out_keys=[out_key], padding="same"),
        ExcludeTransform(_FRAME_TMP),
    )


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


def make_policy_transforms(history=2, pixels_key=PIXELS, out_key=PIXELS_HISTORY, task: str | None = None) -> Compose:
    """``InitTracker`` + the ``history``-frame ``out_key`` (``history``: an int or a ``JOPATConfig``),
    + :class:`TaskIndex` of ``task`` when ``history`` is a task-conditioned ``JOPATConfig``."""
    return Compose(InitTracker(), frame_history(_history(history), pixels_key, out_key),
                   *task_transforms(history, task))


def with_policy_transforms(env: EnvBase, history=2, pixels_key=PIXELS, out_key=PIXELS_HISTORY,
                           task: str | None = None) -> TransformedEnv:
    """Append :func:`make_policy_transforms` to ``env``; an ``InitTracker`` it already has is kept, not doubled."""
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    if not any(isinstance(t, InitTracker) for t in env.transform):
        env.append_transform(InitTracker())
    env.append_transform(frame_history(_history(history), pixels_key, out_key))
    for t in task_transforms(history, task):
        env.append_transform(t)
    return env

"""The env-side TorchRL transforms the JOPAT policy expects, shared by every env and the policy.

* :func:`frame_history` - torchrl ``CatFrames`` writing ``"pixels_history"`` ``uint8 [N, 3, H, W]``
  (``dim=-4``), the ``o_{t-1:t}`` the JOPAT policy conditions on;
* :func:`make_policy_transforms` - ``InitTracker`` (the replanning counter of the receding-horizon
  policy) plus :func:`frame_history`;
* :func:`with_policy_transforms` - appends them to an env (reusing an ``InitTracker`` it already has).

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

from torchrl.envs import CatFrames, Compose, EnvBase, ExcludeTransform, InitTracker, TransformedEnv, UnsqueezeTransform

from jopat_rl.keys import PIXELS, PIXELS_HISTORY

__all__ = ["frame_history", "make_policy_transforms", "with_policy_transforms"]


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


def make_policy_transforms(history=2, pixels_key=PIXELS, out_key=PIXELS_HISTORY) -> Compose:
    """``InitTracker`` + the ``history``-frame ``out_key`` (``history``: an int or a ``JOPATConfig``)."""
    return Compose(InitTracker(), frame_history(_history(history), pixels_key, out_key))


def with_policy_transforms(env: EnvBase, history=2, pixels_key=PIXELS, out_key=PIXELS_HISTORY) -> TransformedEnv:
    """Append :func:`make_policy_transforms` to ``env``; an ``InitTracker`` it already has is kept, not doubled."""
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    if not any(isinstance(t, InitTracker) for t in env.transform):
        env.append_transform(InitTracker())
    env.append_transform(frame_history(_history(history), pixels_key, out_key))
    return env

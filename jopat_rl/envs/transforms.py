"""TorchRL transforms shared by all jopat-rl envs (one layout for every simulator).

* :func:`frame_history` - torchrl ``CatFrames`` writing ``"pixels_history"``
  ``uint8 [N, 3, H, W]`` (``dim=-4``), the ``o_{t-1:t}`` the JOPAT policy conditions on.
* :func:`with_frame_history` - wraps an env with it (plus ``InitTracker``).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> t = frame_history(2)
    >>> cat = t[1]; cat.N, cat.dim, cat.out_keys
    (2, -4, ['pixels_history'])
"""

from __future__ import annotations

from torchrl.envs import CatFrames, Compose, EnvBase, ExcludeTransform, InitTracker, TransformedEnv, UnsqueezeTransform

from jopat_rl.keys import PIXELS, PIXELS_HISTORY

__all__ = ["frame_history", "with_frame_history"]


_FRAME_TMP = "_jopat_frame"


def frame_history(n: int = 2, in_key=PIXELS, out_key=PIXELS_HISTORY) -> Compose:
    """Stack the last ``n`` frames of ``in_key`` (``[3, H, W]``) into ``out_key`` (``[n, 3, H, W]``).

    The frame gets a leading frame axis (``UnsqueezeTransform(dim=-4)``) and torchrl
    ``CatFrames(N=n, dim=-4, padding="same")`` concatenates along it, so the first frame
    of an episode is repeated. ``in_key`` itself is kept.
    """
    if n < 2:
        raise ValueError(f"frame history needs n >= 2, got {n}")
    return Compose(
        UnsqueezeTransform(dim=-4, in_keys=[in_key], out_keys=[_FRAME_TMP]),
        CatFrames(N=n, dim=-4, in_keys=[_FRAME_TMP], out_keys=[out_key], padding="same"),
        ExcludeTransform(_FRAME_TMP),
    )


def with_frame_history(env: EnvBase, n: int = 2, in_key=PIXELS, out_key=PIXELS_HISTORY) -> TransformedEnv:
    """Append :func:`frame_history` (and an ``InitTracker`` if missing) to ``env``."""
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    if not any(isinstance(t, InitTracker) for t in env.transform):
        env.append_transform(InitTracker())
    env.append_transform(frame_history(n, in_key, out_key))
    return env

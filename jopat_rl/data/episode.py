"""One episode of the data pipeline (:class:`Episode`), its validation, and the data error type."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict

from jopat_rl import keys as K

__all__ = ["Episode", "DataError", "validate_episode"]


class DataError(ValueError):
    """Bad input data; the message names the file and/or episode."""


def validate_episode(data: TensorDict, where: str, size: tuple[int, int] | None = None) -> None:
    """Raise :class:`DataError` (prefixed with ``where``, e.g. ``"episode 3 (clip.mp4)"``) unless
    ``pixels`` is uint8 ``[T, 3, H, W]`` (``size = (W, H)`` if given) and every other float entry is
    finite with ``T`` rows."""
    px = data.get(K.PIXELS, None)
    if px is None:
        raise DataError(f"{where}: no {K.PIXELS!r} entry; has {sorted(map(str, data.keys()))}")
    shape = tuple(px.shape)
    if px.ndim != 4 or shape[1] != 3:
        hint = " (channels last? expected channels first [T, 3, H, W])" if px.ndim == 4 and shape[-1] == 3 else ""
        raise DataError(f"{where}: {K.PIXELS!r}: expected [T, 3, H, W], got {list(shape)}{hint}")
    if px.dtype != torch.uint8:
        raise DataError(f"{where}: {K.PIXELS!r}: expected dtype uint8 (0-255), got {px.dtype}")
    if size is not None and (shape[3], shape[2]) != tuple(size):
        raise DataError(f"{where}: {K.PIXELS!r}: expected frames of W x H = {size[0]} x {size[1]}, "
                        f"got {shape[3]} x {shape[2]}")
    for key, value in data.items(True, True):
        if key == K.PIXELS or not isinstance(value, torch.Tensor):
            continue
        if value.shape[0] != shape[0]:
            raise DataError(f"{where}: {key!r} has {value.shape[0]} rows but there are {shape[0]} frames")
        if value.is_floating_point() and not torch.isfinite(value).all():
            bad = (~torch.isfinite(value)).reshape(value.shape[0], -1).any(-1).nonzero().reshape(-1)
            raise DataError(f"{where}: {key!r} has NaN or inf at rows {bad[:10].tolist()}"
                            f"{' ...' if len(bad) > 10 else ''} ({len(bad)} of {value.shape[0]})")


@dataclass


class Episode:
    """One episode: ``data`` TensorDict ``[T]`` (``pixels``, optional ``action``) + tracker input."""

    episode_id: int
    data: TensorDict
    fps: float
    name: str = ""
    track_frames: Any = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.track_frames is None:
            self.track_frames = self.data[K.PIXELS]

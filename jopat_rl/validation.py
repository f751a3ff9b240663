"""Input checks that fail early with the key, the expected shape and the shape found."""

from __future__ import annotations

from collections.abc import Sequence

import torch


def check_shape(key: str, x: torch.Tensor, trailing: Sequence[int], batch_dims: int = 1) -> None:
    """Raise ``ValueError`` unless ``x`` is ``[*batch, *trailing]`` with ``batch_dims`` leading dims."""
    trailing = tuple(int(t) for t in trailing)
    want_ndim = batch_dims + len(trailing)
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"key {key!r}: expected a tensor of shape [B, {', '.join(map(str, trailing))}], got {type(x)}")
    if x.ndim != want_ndim or tuple(x.shape[batch_dims:]) != trailing:
        expected = "[" + ", ".join(["B"] * batch_dims + [str(t) for t in trailing]) + "]"
        raise ValueError(f"key {key!r}: expected shape {expected}, got {list(x.shape)}")


def check_uint8(key: str, x: torch.Tensor) -> None:
    """Frames are ``uint8`` 0-255: a float tensor could be in [0, 1] or 0-255, and guessing is silent."""
    if x.dtype != torch.uint8:
        raise TypeError(f"key {key!r}: expected dtype torch.uint8 (RGB 0-255), got {x.dtype}")


def check_finite(key: str, x: torch.Tensor) -> None:
    if x.is_floating_point() and not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).sum().item()
        raise ValueError(f"key {key!r}: {bad} of {x.numel()} values are NaN or inf (shape {list(x.shape)})")


def require(td, key, hint: str = ""):
    """``td.get(key)`` that names the missing key and what holds it."""
    value = td.get(key, None)
    if value is None:
        present = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
        raise KeyError(f"key {key!r} is missing from the tensordict{hint}; present keys: {present}")
    return value


__all__ = ["check_shape", "check_uint8", "check_finite", "require"]

"""Input checks that fail early with the key, the expected shape and the shape found."""

from __future__ import annotations

from collections.abc import Sequence

import torch


def check_shape(key: str, x: torch.Tensor, trailing: Sequence[int | None], batch_dims: int = 1, *,
                dtype: torch.dtype | None = None, where: str | None = None) -> None:
    """Raise ``ValueError`` unless ``x`` is ``[*batch, *trailing]`` with ``batch_dims`` leading dims.

    ``None`` in ``trailing`` accepts any size there. The message names ``key`` (or ``where``, e.g.
    ``"episode 3 pixels"``), the expected shape and the shape found; with ``dtype`` the dtype is checked too.
    """
    name = f"key {key!r}" if where is None else where
    want = ["B"] * batch_dims + ["*" if t is None else str(int(t)) for t in trailing]
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor of shape [{', '.join(want)}], got {type(x)}")
    tail = tuple(x.shape[batch_dims:])
    ok = x.ndim == batch_dims + len(trailing) and all(t is None or int(t) == s for t, s in zip(trailing, tail))
    if not ok:
        raise ValueError(f"{name}: expected shape [{', '.join(want)}], got {list(x.shape)}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {x.dtype}")


def check_uint8(key: str, x: torch.Tensor) -> None:
    """Frames are ``uint8`` 0-255: a float tensor could be in [0, 1] or 0-255, and guessing is silent."""
    if x.dtype != torch.uint8:
        raise TypeError(f"key {key!r}: expected dtype torch.uint8 (RGB 0-255), got {x.dtype}")


def check_finite(key: str, x: torch.Tensor, valid: torch.Tensor | None = None) -> None:
    """Raise ``ValueError`` naming ``key`` and the count if ``x`` holds NaN or inf.

    ``valid`` (bool, e.g. ``[B]``, broadcast from the left) limits the check to those entries,
    as ``check_finite(key, x[valid])`` would, without the boolean indexing: that gathers a copy
    and waits for the mask's count on the host. Either way one host sync, the test itself; the
    message (computed only on failure) describes ``x[valid]``.
    """
    if not x.is_floating_point():
        return
    finite = torch.isfinite(x)
    if valid is not None:
        finite = finite | ~valid.reshape(valid.shape + (1,) * (x.ndim - valid.ndim))
    if not finite.all():
        x = x if valid is None else x[valid]
        bad = (~torch.isfinite(x)).sum().item()
        raise ValueError(f"key {key!r}: {bad} of {x.numel()} values are NaN or inf (shape {list(x.shape)})")


def check_range(key: str, x: torch.Tensor, lo: float, hi: float, meaning: str = "") -> None:
    """Raise ``ValueError`` naming ``key`` unless every value of ``x`` is finite and in ``[lo, hi]``.

    One pass and one host sync cover both (NaN fails every comparison); the message, computed only
    on failure, says whether values are NaN/inf or out of range, with the range expected and found.
    """
    if not x.numel() or bool(((x >= lo) & (x <= hi)).all()):
        return
    check_finite(key, x)
    found = f"[{x.min().item():.6g}, {x.max().item():.6g}]"
    raise ValueError(f"key {key!r}: expected values in [{lo:g}, {hi:g}]{meaning}, got values in {found} "
                     f"(shape {list(x.shape)}, dtype {x.dtype})")


def check_index(key: str, x: torch.Tensor, batch: int) -> None:
    """Raise unless ``x`` is an integer tensor of ``batch`` indices (``[B]``, or ``[B, 1]``).

    A float index would be truncated by ``.long()``, and a wrong count fail deep inside a reshape.
    The range is checked where the number of entries is known (the task encoder).
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"key {key!r}: expected an integer tensor of shape [{batch}], got {type(x).__name__}")
    if x.dtype == torch.bool or x.is_floating_point() or x.is_complex():
        raise TypeError(f"key {key!r}: expected an integer (torch.long) index of shape [{batch}], got dtype "
                        f"{x.dtype}; a float index would be truncated")
    if x.numel() != batch:
        raise ValueError(f"key {key!r}: expected one index per sample, shape [{batch}], got {list(x.shape)}")


def check_probability(key: str, x: torch.Tensor) -> None:
    """Raise ``ValueError`` naming ``key`` unless ``x`` is boolean or every value lies in [0, 1].

    For visibility targets of a BCE loss: 0..255 "mask" images or -1 placeholders would make the
    loss unbounded below. Booleans (what the data pipeline writes) need no pass over the values.
    """
    if x.dtype == torch.bool:
        return
    if x.is_complex():
        raise ValueError(f"key {key!r}: expected booleans or values in [0, 1], got dtype {x.dtype}")
    if x.numel() and not bool(((x >= 0) & (x <= 1)).all()):
        lo, hi = x.min().item(), x.max().item()
        raise ValueError(f"key {key!r}: expected booleans or values in [0, 1] (visible = 1), got values in "
                         f"[{lo}, {hi}] ({x.dtype}); e.g. pass `visibility > 0` for a 0..255 mask")


def require(td, key, hint: str = ""):
    """``td.get(key)`` that names the missing key and what holds it."""
    value = td.get(key, None)
    if value is None:
        present = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
        raise KeyError(f"key {key!r} is missing from the tensordict{hint}; present keys: {present}")
    return value


__all__ = ["check_shape", "check_uint8", "check_finite", "check_range", "check_index", "check_probability", "require"]

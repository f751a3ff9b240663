"""Learning-rate schedules: constant or cosine, both with linear warmup (paper: 1000 steps).

The paper pretrains with a constant LR and finetunes with a cosine decay, both after 1000
linear warmup steps. The multiplier of the base LR at step ``s`` (``s`` = optimizer steps
taken so far) is::

    warmup:   (s + 1) / warmup_steps                       for s < warmup_steps
    constant: 1
    cosine:   min_ratio + (1 - min_ratio) * 0.5 * (1 + cos(pi * p)),
              p = (s - warmup_steps) / max(1, total_steps - warmup_steps), clipped to [0, 1]

:func:`make_lr_schedule` returns a ``torch.optim.lr_scheduler.LambdaLR``, whose ``state_dict``
is saved in the checkpoints, so a resumed run continues on the same curve.

Example:
    >>> import torch
    >>> opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    >>> sched = make_lr_schedule(opt, "cosine", warmup_steps=2, total_steps=10)
    >>> [round(lr_multiplier(s, "cosine", 2, 10), 3) for s in (0, 1, 2, 6, 10)]
    [0.5, 1.0, 1.0, 0.5, 0.0]
"""

from __future__ import annotations

import functools
import math

import torch

__all__ = ["SCHEDULES", "lr_multiplier", "make_lr_schedule"]

SCHEDULES = ("constant", "cosine")


def lr_multiplier(step: int, kind: str, warmup_steps: int, total_steps: int, min_ratio: float = 0.0) -> float:
    """Factor applied to the base learning rate after ``step`` optimizer steps."""
    if kind not in SCHEDULES:
        raise ValueError(f"lr schedule must be one of {SCHEDULES}, got {kind!r}")
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    if kind == "constant":
        return 1.0
    progress = min(1.0, max(0.0, (step - warmup_steps) / max(1, total_steps - warmup_steps)))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_lr_schedule(optimizer: torch.optim.Optimizer, kind: str = "constant", warmup_steps: int = 0,
                     total_steps: int = 1, min_ratio: float = 0.0) -> torch.optim.lr_scheduler.LambdaLR:
    """``LambdaLR`` following :func:`lr_multiplier`; call ``.step()`` after every ``optimizer.step()``."""
    if kind not in SCHEDULES:
        raise ValueError(f"lr schedule must be one of {SCHEDULES}, got {kind!r}")
    if warmup_steps < 0 or total_steps < 1:
        raise ValueError(f"need warmup_steps >= 0 and total_steps >= 1, got {warmup_steps}, {total_steps}")
    if not 0.0 <= min_ratio <= 1.0:
        raise ValueError(f"min_ratio must lie in [0, 1], got {min_ratio}")
    fn = functools.partial(lr_multiplier, kind=kind, warmup_steps=warmup_steps, total_steps=total_steps,
                           min_ratio=min_ratio)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, fn)

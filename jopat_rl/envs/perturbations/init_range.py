"""Widen the range the task objects start in (the one perturbation that moves the physics)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jopat_rl.envs.perturbations.base import Perturbation, _mw

__all__ = ["WidenInitRange", "WidenInitRangeState"]


@dataclass
class WidenInitRangeState:
    """One env's runtime state: the offset added at the last reset (``[0, ...]`` if none fit)."""

    last_offset: list = field(default_factory=list)


@dataclass
class WidenInitRange(Perturbation):
    """Widen the objects' initial-position range by ``margin`` metres on each side.

    Meta-World fixes each layout's object (and goal) position in the task's ``rand_vec``; this
    adds ``U(-margin, margin)`` to its ``dims`` (default the object's x, y: ``rand_vec[0:2]``), so
    the start positions cover the original range grown by ``margin`` per side. Meta-World's
    ``reset_model`` of reach/push loops until object and goal are ``min_goal_distance`` apart;
    draws that violate it are redrawn (up to 50 times, then the layout is kept unchanged).
    The offset drawn at the last reset is in the env's state (``WidenInitRangeState.last_offset``).
    """

    name: str = "widen_init"
    margin: float = 0.05
    dims: tuple[int, ...] = (0, 1)
    min_goal_distance: float = 0.15

    def start(self, env) -> WidenInitRangeState:
        return WidenInitRangeState()

    def before_reset(self, env, rng, state: WidenInitRangeState):
        raw = _mw(env)
        vec = np.asarray(raw._last_rand_vec, np.float64).copy()
        dims = [d for d in self.dims if d < len(vec)]
        for _ in range(50):
            off = rng.uniform(-self.margin, self.margin, len(dims))
            new = vec.copy()
            new[dims] += off
            if len(new) < 6 or np.linalg.norm(new[:2] - new[3:5]) >= self.min_goal_distance:
                raw._last_rand_vec = new
                state.last_offset = off.tolist()
                return
        state.last_offset = [0.0] * len(dims)

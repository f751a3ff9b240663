"""Light intensity and position changes at every reset, around the nominal lights of the env's model."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from jopat_rl.envs.perturbations.base import Perturbation, _mw

__all__ = ["Lighting", "LightingState"]


@dataclass
class LightingState:
    """One env's runtime state: the nominal light values, captured from ``model`` at its first
    reset (captured again if the env's model is replaced)."""

    model: Any = None
    diffuse: np.ndarray | None = None
    specular: np.ndarray | None = None
    pos: np.ndarray | None = None
    headlight_diffuse: np.ndarray | None = None
    headlight_ambient: np.ndarray | None = None


@dataclass
class Lighting(Perturbation):
    """Scale every light's diffuse/specular colour (and the headlight) by ``U(lo, hi)`` and shift
    light positions by +-``pos`` m, at every reset."""

    name: str = "lighting"
    lo: float = 0.3
    hi: float = 1.6
    pos: float = 0.3

    def start(self, env) -> LightingState:
        return LightingState()

    def after_reset(self, env, rng, state: LightingState):
        m = _mw(env).model
        if state.model is not m:
            state.model = m
            state.diffuse, state.specular, state.pos = m.light_diffuse.copy(), m.light_specular.copy(), m.light_pos.copy()
            state.headlight_diffuse = np.array(m.vis.headlight.diffuse)
            state.headlight_ambient = np.array(m.vis.headlight.ambient)
        s = rng.uniform(self.lo, self.hi, (m.nlight, 1))
        m.light_diffuse[:] = np.clip(state.diffuse * s, 0, 1)
        m.light_specular[:] = np.clip(state.specular * s, 0, 1)
        m.light_pos[:] = state.pos + rng.uniform(-self.pos, self.pos, state.pos.shape)
        h = rng.uniform(self.lo, self.hi)
        m.vis.headlight.diffuse = np.clip(state.headlight_diffuse * h, 0, 1)
        m.vis.headlight.ambient = np.clip(state.headlight_ambient * h, 0, 1)

"""Colour and texture changes at every reset, around the nominal materials of the env's model."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from jopat_rl.envs.perturbations.base import Perturbation, _mw

__all__ = ["Recolour", "RecolourState"]


@dataclass
class RecolourState:
    """One env's runtime state: the nominal colours and material ids, and which geoms are static
    (world-welded), captured from ``model`` at its first reset (again if the model is replaced)."""

    model: Any = None
    mat_rgba: np.ndarray | None = None
    geom_rgba: np.ndarray | None = None
    geom_matid: np.ndarray | None = None
    static: np.ndarray | None = None


@dataclass
class Recolour(Perturbation):
    """Colour and texture shift at every reset: every material's ``rgba`` (which multiplies its
    texture) and the ``rgba`` of static geoms get a random tint of ``strength``; with
    ``swap_textures`` the materials of static (world-welded) geoms are permuted among them."""

    name: str = "recolour"
    strength: float = 0.6
    swap_textures: bool = True

    def start(self, env) -> RecolourState:
        return RecolourState()

    def after_reset(self, env, rng, state: RecolourState):
        m = _mw(env).model
        if state.model is not m:
            state.model = m
            state.mat_rgba, state.geom_rgba, state.geom_matid = m.mat_rgba.copy(), m.geom_rgba.copy(), m.geom_matid.copy()
            state.static = np.flatnonzero(m.body_weldid[m.geom_bodyid] == 0)
        mat_rgba, geom_rgba, matid, static = state.mat_rgba, state.geom_rgba, state.geom_matid, state.static
        tint = 1.0 + self.strength * rng.uniform(-1, 1, (m.nmat, 3))
        m.mat_rgba[:] = mat_rgba
        m.mat_rgba[:, :3] = np.clip(mat_rgba[:, :3] * tint, 0, 1)
        m.geom_rgba[:] = geom_rgba
        gt = 1.0 + self.strength * rng.uniform(-1, 1, (len(static), 3))
        m.geom_rgba[static, :3] = np.clip(geom_rgba[static, :3] * gt, 0, 1)
        m.geom_matid[:] = matid
        if self.swap_textures:
            with_mat = static[matid[static] >= 0]
            if len(with_mat) > 1:
                m.geom_matid[with_mat] = matid[with_mat][rng.permutation(len(with_mat))]

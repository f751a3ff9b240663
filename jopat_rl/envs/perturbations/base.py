"""The perturbation hooks (:class:`Perturbation`) and the per-env runtime that calls them
(:class:`PerturbationSet`).

A :class:`Perturbation` is configuration only: its dataclass fields are what the user sets, and
the hooks do not write to it. What a perturbation remembers while an env runs (nominal values
captured at the first reset, counters, the last draw) lives in the object its :meth:`start`
returns; :class:`PerturbationSet` keeps one per env and hands it to every hook. So one config
object, or one list of them, can be given to many envs (an env factory) without the envs
sharing state.

:func:`rebuild_with_spec_edits` is how the ``edit_spec`` hooks are applied: the env's model is
recompiled once, at construction (:meth:`PerturbationSet.build`).
"""
from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import mujoco
import numpy as np

__all__ = ["Perturbation", "PerturbationSet", "rebuild_with_spec_edits"]


@dataclass
class Perturbation:
    """Base class: all hooks are no-ops. ``name`` identifies the perturbation in tables.

    Subclasses add configuration fields only. Runtime state goes in the object :meth:`start`
    returns, which the hooks receive as ``state``.
    """

    name: str = "none"

    def start(self, env) -> Any:
        """A fresh runtime state for one env (called once per env, after the model edits)."""
        return None

    def edit_spec(self, spec: mujoco.MjSpec, env) -> None:  # noqa: D401 - hook
        """Edit the model before it is compiled (only called once, at env construction)."""

    def before_reset(self, env, rng: np.random.Generator, state: Any) -> None:
        """Called after the layout is set, before the simulator reset."""

    def after_reset(self, env, rng: np.random.Generator, state: Any) -> None:
        """Called after the simulator reset (``mj_forward`` follows)."""

    def before_step(self, env, rng: np.random.Generator, state: Any) -> None:
        """Called before every simulator step."""

    @property
    def edits_model(self) -> bool:
        return type(self).edit_spec is not Perturbation.edit_spec

    def describe(self) -> dict:
        """The configuration (every dataclass field)."""
        return asdict(self)


def _mw(env):
    """The raw Meta-World env of a :class:`MetaWorldEnv` (or a raw env itself)."""
    return getattr(env, "_env", env)


def rebuild_with_spec_edits(env, perturbations: Sequence[Perturbation]) -> None:
    """Recompile ``env``'s Meta-World model with the ``edit_spec`` of ``perturbations``.

    The model is re-read from its XML as an ``MjSpec``, edited, compiled, and swapped into the
    Meta-World env (``model``, ``data``); the fields Meta-World changes at construction (the
    mocap weld ``eq_data``) are copied over. Inserted bodies must be static and visual-only so
    ``qpos``/``qvel`` keep their layout (checked).
    """
    raw = _mw(env)
    old = raw.model
    spec = mujoco.MjSpec.from_file(raw.fullpath)
    for p in perturbations:
        p.edit_spec(spec, env)
    model = spec.compile()
    if (model.nq, model.nv, model.nu, model.neq) != (old.nq, old.nv, old.nu, old.neq):
        raise ValueError("perturbation model edits must not add joints, actuators or equalities "
                         f"(nq/nv/nu/neq {old.nq}/{old.nv}/{old.nu}/{old.neq} -> "
                         f"{model.nq}/{model.nv}/{model.nu}/{model.neq})")
    model.eq_data[:] = old.eq_data
    model.opt.timestep = old.opt.timestep
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, old.vis.global_.offwidth)
    model.vis.global_.offheight = max(model.vis.global_.offheight, old.vis.global_.offheight)
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = raw.data.qpos, raw.data.qvel
    mujoco.mj_forward(model, data)
    raw.model, raw.data = model, data
    renderer = getattr(raw, "mujoco_renderer", None)
    if renderer is not None:  # gymnasium's own renderer (unused by jopat-rl) must not keep the old model
        try:
            renderer.close()
        except Exception:  # noqa: BLE001
            pass
        renderer.model, renderer.data = model, data


class PerturbationSet:
    """One env's perturbations: the config objects, one seeded generator and one runtime state each.

    Generator ``i`` is seeded from ``(env seed, i, crc32(name))``, so the same seed gives the same
    perturbed episodes and adding a perturbation does not change the draws of the others.
    ``items`` are the caller's config objects (not copied, never written to); ``states[i]`` is
    what ``items[i].start(env)`` returned, created by :meth:`build` (or at the first hook).
    :meth:`seed` re-seeds the generators and leaves the states alone.
    """

    def __init__(self, perturbations: Sequence[Perturbation] = (), seed: int | None = 0):
        for p in perturbations:
            if not isinstance(p, Perturbation):
                raise TypeError(f"perturbations: expected Perturbation objects, got {type(p).__name__}")
        self.items = list(perturbations)
        self.names = [p.name for p in self.items]
        self.states: list | None = None
        self.seed(seed)

    def __iter__(self):
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)

    def __bool__(self) -> bool:
        return bool(self.items)

    def seed(self, seed: int | None) -> None:
        base = 0 if seed is None else int(seed)
        self.rngs = [np.random.default_rng([base & 0xFFFFFFFF, i, zlib.crc32(p.name.encode())])
                     for i, p in enumerate(self.items)]

    def build(self, env) -> None:
        """Compile the model edits into ``env`` and start the runtime states."""
        editing = [p for p in self.items if p.edits_model]
        if editing:
            rebuild_with_spec_edits(env, editing)
        self.start(env)

    def start(self, env) -> None:
        """Fresh runtime states for ``env`` (what :meth:`build` does after the model edits)."""
        self.states = [p.start(env) for p in self.items]

    def _running(self, env):
        if self.states is None:
            self.start(env)
        return zip(self.items, self.rngs, self.states)

    def before_reset(self, env) -> None:
        for p, r, s in self._running(env):
            p.before_reset(env, r, s)

    def after_reset(self, env) -> None:
        for p, r, s in self._running(env):
            p.after_reset(env, r, s)
        if self.items:
            raw = _mw(env)
            mujoco.mj_forward(raw.model, raw.data)

    def before_step(self, env) -> None:
        for p, r, s in self._running(env):
            p.before_step(env, r, s)

    def describe(self) -> list[dict]:
        return [p.describe() for p in self.items]

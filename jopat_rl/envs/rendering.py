"""Shared MuJoCo offscreen-rendering helpers for the simulated envs.

The software (llvmlite / Mesa) renderer used on CPU-only machines is dominated by
shadows, reflections and multi-sample anti-aliasing. :func:`make_renderer` turns all
three off by default (``fast=True``; the speed-up is in ``docs/performance.md``); pass ``fast=False``
to keep MuJoCo's defaults (nicer pictures, e.g. for figures).

Headless machines need an offscreen GL backend (``MUJOCO_GL=egl`` or ``osmesa``). Importing a
jopat-rl module never touches ``MUJOCO_GL``; :func:`default_headless_gl`, called when an env or a
renderer is built, picks EGL only when ``MUJOCO_GL`` is unset and there is no display.

Example:
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")  # doctest: +SKIP
    >>> import mujoco
    >>> from jopat_rl.envs.rendering import make_renderer
    >>> model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><camera name='c' pos='0 0 1'/>"
    ...     "<geom type='sphere' size='.1'/></worldbody></mujoco>")
    >>> data = mujoco.MjData(model)
    >>> renderer = make_renderer(model, 64, 64)  # fast settings
    >>> renderer.update_scene(data, camera="c"); renderer.render().shape
    (64, 64, 3)
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import mujoco

__all__ = [
    "RenderSettings",
    "apply_fast_settings",
    "make_renderer",
    "close_renderer",
]


@dataclass(frozen=True)
class RenderSettings:
    """Quality switches for offscreen rendering.

    ``RenderSettings()`` is the fast default (no MSAA, shadows or reflections);
    ``RenderSettings.quality()`` keeps MuJoCo's own defaults.
    """

    offsamples: int = 0
    shadows: bool = False
    reflections: bool = False

    @classmethod
    def quality(cls) -> "RenderSettings":
        return cls(offsamples=4, shadows=True, reflections=True)


def apply_fast_settings(model: mujoco.MjModel, scene: mujoco.MjvScene | None = None,
                        settings: RenderSettings = RenderSettings()) -> None:  # noqa: B008
    """Apply ``settings`` to ``model`` (MSAA) and, if given, to ``scene`` (shadow/reflection flags)."""
    model.vis.quality.offsamples = int(settings.offsamples)
    if scene is not None:
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(settings.shadows)
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(settings.reflections)


def default_headless_gl() -> None:
    """Use EGL when ``MUJOCO_GL`` is unset and there is no display (MuJoCo would pick GLFW, which
    cannot open a context headless). A ``MUJOCO_GL`` the user set, or a machine with a display, is
    left alone. MuJoCo binds its GL context class when it is imported, so if that bound the default
    (GLFW), the EGL class is bound in its place; sub-processes inherit ``MUJOCO_GL``."""
    if os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    if not sys.platform.startswith("linux"):
        return
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from mujoco import gl_context
    from mujoco.egl import GLContext

    gl_context.GLContext = GLContext


def make_renderer(model: mujoco.MjModel, height: int, width: int, fast: bool | RenderSettings = True
                  ) -> mujoco.Renderer:
    """Create a ``mujoco.Renderer`` of ``height x width``, with fast settings unless ``fast=False``.

    The model's offscreen buffer is enlarged if needed, so any size works.
    """
    default_headless_gl()
    settings = fast if isinstance(fast, RenderSettings) else (RenderSettings() if fast else None)
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    if settings is not None:
        model.vis.quality.offsamples = int(settings.offsamples)  # read when the GL context is made
    renderer = mujoco.Renderer(model, height=int(height), width=int(width))
    if settings is not None:
        apply_fast_settings(model, renderer.scene, settings)
    return renderer


def close_renderer(renderer: mujoco.Renderer | None) -> None:
    """Close a renderer, ignoring the EGL errors some drivers raise at teardown."""
    if renderer is None:
        return
    try:
        renderer.close()
    except Exception:  # noqa: BLE001 - teardown must not mask the caller's own errors
        pass

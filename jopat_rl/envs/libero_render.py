"""LIBERO renders whose frames nobody reads, skipped: :class:`SettleRenderLiberoEnv`.

LIBERO renders every camera at each step of a reset (the hard reset's sensor checks, the forced
observations of ``reset`` and ``set_init_state``, 10 settle steps) and torchrl keeps only the last frame.
Ours because neither robosuite nor torchrl's ``LiberoWrapper`` can skip a render; the frames the env returns
are bitwise those of LIBERO's default path (``tests/test_libero_render.py``).
"""

from __future__ import annotations

import numpy as np
from torchrl.envs import LiberoEnv

__all__ = ["SettleRenderLiberoEnv"]


class _RenderGate:
    """A switch the camera sensors read: while ``skip`` is set they return a blank frame instead of
    rendering. Only the sensor's output changes: robosuite's observable timers, the sim and the render
    context see the same calls, so the next frame rendered is the one LIBERO would have rendered."""

    def __init__(self):
        self.skip = False
        self.skipped = 0  # renders saved, for benchmarks/bench_libero_step.py

    def wrap(self, sensor, shape):
        blank = np.zeros(shape, np.uint8)

        def gated(obs_cache):
            if self.skip:
                self.skipped += 1
                return blank
            return sensor(obs_cache)

        gated.__modality__ = sensor.__modality__  # robosuite's ``@sensor`` tag, checked by ``Observable``
        gated.__name__ = getattr(sensor, "__name__", "camera_rgb")
        return gated


def _install_render_gate(robosuite_env, gate: _RenderGate) -> None:
    """Route ``robosuite_env``'s camera sensors through ``gate``.

    robosuite rebuilds every sensor at each hard reset (``_setup_observables`` calls
    ``_create_camera_sensors``, its per-camera hook), so the hook is wrapped on the instance, and the
    sensors built at construction are swapped for gated ones (for ``hard_reset=False``, which keeps them). Our code because neither
    robosuite nor torchrl's ``LiberoWrapper`` can skip a render."""
    create = robosuite_env._create_camera_sensors

    def create_gated(cam_name, cam_w, cam_h, cam_d, cam_segs, modality="image"):
        sensors, names = create(cam_name, cam_w=cam_w, cam_h=cam_h, cam_d=cam_d, cam_segs=cam_segs,
                                modality=modality)
        if cam_d or cam_segs is not None:  # depth/segmentation ride on the RGB render: keep them real
            return sensors, names
        return [gate.wrap(s, (cam_h, cam_w, 3)) if n == f"{cam_name}_image" else s
                for s, n in zip(sensors, names)], names

    robosuite_env._create_camera_sensors = create_gated
    for cam, w, h, d, segs in zip(robosuite_env.camera_names, robosuite_env.camera_widths,
                                  robosuite_env.camera_heights, robosuite_env.camera_depths,
                                  robosuite_env.camera_segmentations):
        name = f"{cam}_image"
        if name in robosuite_env._observables and not d and segs is None:
            robosuite_env.modify_observable(name, "sensor", gate.wrap(robosuite_env._observables[name]._sensor, (h, w, 3)))


class SettleRenderLiberoEnv(LiberoEnv):
    """torchrl's ``LiberoEnv`` that renders, during a reset, only the frame the reset returns: that of the
    last settle step. LIBERO renders every camera at each of them (the hard reset's sensor checks, the
    forced observations of ``reset`` and ``set_init_state``, 10 settle steps) and torchrl discards all
    but the last. ``make_libero_env(render_discarded_frames=False)``, the default, builds this one."""

    def _build_env(self, *args, **kwargs):
        env = super()._build_env(*args, **kwargs)
        self._render_gate = _RenderGate()
        _install_render_gate(env.env, self._render_gate)
        return env

    def _reset(self, tensordict=None, **kwargs):
        gate, settle = self._render_gate, self.settle_steps
        if settle < 1:  # the frame comes from reset / set_init_state: render them
            return super()._reset(tensordict, **kwargs)
        ctrl, done = self._env, [0]
        step, own = ctrl.step, vars(ctrl).get("step")  # ``own``: a wrapper someone set on the instance

        def settle_step(action):
            done[0] += 1
            gate.skip = done[0] < settle  # render the last settle step: its frame is returned
            return step(action)

        gate.skip = True
        ctrl.step = settle_step  # only for this reset: torchrl's ``_reset`` calls ``self._env.step``
        try:
            return super()._reset(tensordict, **kwargs)
        finally:
            if own is None:
                del ctrl.step
            else:
                ctrl.step = own
            gate.skip = False

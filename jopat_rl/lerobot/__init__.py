"""JOPAT as a LeRobot policy plugin: ``--policy.type=jopat --policy.discover_packages_path=jopat_rl.lerobot``.

LeRobot 0.4.4 loads third-party policies by importing this package and all its modules
(``lerobot.configs.parser.load_plugin``), then finds, by name, ``JOPATLeRobotConfig`` in
:mod:`~jopat_rl.lerobot.configuration_jopat` (registered as ``"jopat"``), ``JOPATLeRobotPolicy`` in
:mod:`~jopat_rl.lerobot.modeling_jopat` (LeRobot derives the policy's class name from the config's:
``<X>Config`` -> ``<X>Policy``, module ``configuration_*`` -> ``modeling_*``; the names say they are
the LeRobot side of :class:`~jopat_rl.JOPATConfig` and the JOPAT model) and
``make_jopat_pre_post_processors`` (named from the type string ``"jopat"``) in
:mod:`~jopat_rl.lerobot.processor_jopat`. :mod:`~jopat_rl.lerobot.so101` makes the SO-101 sim's
``--env.type=so101`` loadable under lerobot 0.4.4 and maps the policy's end-effector actions to
joint targets for a LeRobot ``Robot`` in the record loop. docs/lerobot.md has the commands.

The policy wraps the project's own :class:`~jopat_rl.modules.JOPATWorldModel` and
:class:`~jopat_rl.objectives.JOPATLoss`: the TorchRL and the LeRobot front doors share one model.
The names below are imported on first use, so ``import jopat_rl.lerobot`` stays cheap and
``import jopat_rl`` never imports lerobot.
"""
from __future__ import annotations

import importlib

_WHERE = {
    "JOPATLeRobotConfig": "configuration_jopat",
    "JOPATLeRobotPolicy": "modeling_jopat",
    "lerobot_batch_to_jopat": "modeling_jopat",
    "make_jopat_pre_post_processors": "processor_jopat",
    "EEDeltaToJoints": "so101",
    "register_so101_env": "so101",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

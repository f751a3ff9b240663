"""TorchRL environments for jopat-rl: Meta-World (embedded default), SO-101 (sim and real), LIBERO.

All envs share one key layout (see :mod:`jopat_rl.keys` and ``docs/envs.md``):
``"pixels"`` uint8 ``[3, H, W]``, ``"state"`` float ``[S]``, ``("next", "success")`` bool ``[1]``.

Simulator packages are optional extras; they are imported when an env is built.
"""

from jopat_rl.envs.libero import LIBERO_MAX_STEPS, LIBERO_SUITES, make_libero_env
from jopat_rl.envs.metaworld import METAWORLD_CAMERAS, MetaWorldEnv, make_metaworld_env
from jopat_rl.envs.rendering import RenderSettings, make_renderer
from jopat_rl.envs.so101 import SO101SimEnv, make_so101_env
from jopat_rl.envs.so101_robot import SimSO101Robot, SO101Kinematics, SO101RobotEnv

__all__ = [
    "LIBERO_MAX_STEPS",
    "LIBERO_SUITES",
    "make_libero_env",
    "METAWORLD_CAMERAS",
    "MetaWorldEnv",
    "make_metaworld_env",
    "RenderSettings",
    "make_renderer",
    "SO101SimEnv",
    "make_so101_env",
    "SimSO101Robot",
    "SO101Kinematics",
    "SO101RobotEnv",
]

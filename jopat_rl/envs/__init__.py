"""TorchRL environments for jopat-rl: Meta-World (embedded default), SO-101 (sim and real), LIBERO.

All envs share one key layout (see :mod:`jopat_rl.keys` and ``docs/envs.md``):
``"pixels"`` uint8 ``[3, H, W]``, ``"state"`` float ``[S]``, ``("next", "success")`` bool ``[1]``.

Simulator packages are optional extras, so the submodules import them lazily.
"""

from jopat_rl.envs.metaworld import METAWORLD_CAMERAS, MetaWorldEnv, make_metaworld_env
from jopat_rl.envs.rendering import RenderSettings, make_renderer
from jopat_rl.envs.transforms import frame_history, with_frame_history

__all__ = [
    "METAWORLD_CAMERAS",
    "MetaWorldEnv",
    "make_metaworld_env",
    "RenderSettings",
    "make_renderer",
    "frame_history",
    "with_frame_history",
]

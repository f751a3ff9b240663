"""jopat-rl: TorchRL components for JOPAT, the JOint Pixel-And-Track world-action model."""

from jopat_rl.config import VARIANTS, JOPATConfig

__version__ = "0.1.0"
__all__ = ["JOPATConfig", "VARIANTS"]

"""jopat-rl: TorchRL components for JOPAT, the JOint Pixel-And-Track world-action model."""

from jopat_rl.config import VARIANTS, JOPATConfig

__version__ = "0.1.0"
__all__ = ["JOPATConfig", "VARIANTS", "evaluate"]


def __getattr__(name):
    # The evaluation harness pulls in torchrl's collectors; import it only when asked for.
    if name == "evaluate":
        from jopat_rl.evaluation import evaluate

        return evaluate
    raise AttributeError(f"module 'jopat_rl' has no attribute {name!r}")

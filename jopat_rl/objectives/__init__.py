"""TorchRL loss modules for JOPAT."""

from jopat_rl.objectives.jopat_loss import JOPATLoss, masked_mean

__all__ = ["JOPATLoss", "masked_mean"]

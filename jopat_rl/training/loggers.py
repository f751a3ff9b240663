"""torchrl loggers for the recipes: CSV by default; TensorBoard and W&B (offline) as options.

``make_logger("csv", run_dir, "pretrain")`` writes ``run_dir/logs/pretrain/scalars/<name>.csv``
through :class:`torchrl.record.loggers.CSVLogger`. ``"tensorboard"`` needs the ``tensorboard``
package and ``"wandb"`` the ``wandb`` package (run offline: ``WANDB_MODE=offline``, nothing is
uploaded); neither is part of the default stack, so asking for one without it installed fails
*before* training with a message naming the package. ``"none"`` disables logging.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

__all__ = ["LOGGERS", "make_logger", "check_logger_available"]

LOGGERS = ("csv", "tensorboard", "wandb", "none")
_NEEDS = {"tensorboard": "tensorboard", "wandb": "wandb"}


def check_logger_available(kind: str) -> None:
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {LOGGERS}, got {kind!r}")
    pkg = _NEEDS.get(kind)
    if pkg and importlib.util.find_spec(pkg) is None:
        raise ValueError(f"logger={kind!r} needs the {pkg!r} package, which is not installed; use logger=csv")


def make_logger(kind: str, run_dir: str | os.PathLike, exp_name: str):
    """A torchrl ``Logger`` (or ``None`` for ``"none"``) writing under ``run_dir/logs``."""
    check_logger_available(kind)
    if kind == "none":
        return None
    log_dir = Path(run_dir) / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    if kind == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir))
    os.environ.setdefault("WANDB_MODE", "offline")
    from torchrl.record.loggers.wandb import WandbLogger

    return WandbLogger(exp_name=exp_name, save_dir=str(log_dir), offline=True, project="jopat-rl")

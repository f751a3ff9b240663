"""torchrl loggers for jopat-rl: :func:`make_logger` over torchrl's ``get_logger``, and an mp4 sink.

``make_logger("csv", run_dir, "pretrain")`` returns torchrl's ``get_logger("csv", run_dir/logs,
"pretrain")``, which writes ``run_dir/logs/pretrain/scalars/<name>.csv``. What it adds to
``get_logger`` is only what that lacks:

* ``"none"`` disables logging (returns ``None``);
* a logger whose package is missing (``tensorboard``, ``wandb``) fails *before* training, with a
  message naming the package;
* W&B runs offline (``WANDB_MODE=offline``): nothing is uploaded.

:class:`MP4Logger` is a torchrl :class:`~torchrl.record.loggers.Logger` that writes each
``log_video`` call to one mp4 file through PyAV. torchrl's own loggers encode mp4 through
torchcodec, which needs the FFmpeg shared libraries on the system; PyAV bundles its own FFmpeg,
so rollout videos work on a machine without them.

Example:
    >>> import tempfile, torch
    >>> logger = MP4Logger("rollouts", tempfile.mkdtemp(), fps=10)
    >>> logger.log_video("episode_0", torch.zeros(1, 4, 3, 16, 16, dtype=torch.uint8))
    >>> [p.name for p in logger.files]
    ['episode_0.mp4']
"""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path
from typing import Sequence

import torch
from torchrl.record.loggers import Logger

__all__ = ["LOGGERS", "make_logger", "check_logger_available", "MP4Logger"]

LOGGERS = ("csv", "tensorboard", "wandb", "none")
_NEEDS = {"tensorboard": "tensorboard", "wandb": "wandb"}


def check_logger_available(kind: str) -> None:
    """Raise ``ValueError`` unless ``kind`` is one of :data:`LOGGERS` and its package is installed."""
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {LOGGERS}, got {kind!r}")
    pkg = _NEEDS.get(kind)
    if pkg and importlib.util.find_spec(pkg) is None:
        raise ValueError(f"logger={kind!r} needs the {pkg!r} package, which is not installed; use logger=csv")


def make_logger(kind: str, run_dir: str | os.PathLike, exp_name: str) -> Logger | None:
    """torchrl's ``get_logger(kind, run_dir/logs, exp_name)``, or ``None`` for ``"none"``."""
    from torchrl.record.loggers import get_logger

    check_logger_available(kind)
    if kind == "none":
        return None
    log_dir = Path(run_dir) / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    kwargs = {}
    if kind == "wandb":
        os.environ.setdefault("WANDB_MODE", "offline")
        kwargs["wandb_kwargs"] = {"offline": True, "project": "jopat-rl"}
    return get_logger(kind, str(log_dir), exp_name, **kwargs)


class MP4Logger(Logger):
    """A torchrl ``Logger`` whose ``log_video`` writes ``log_dir/<name>.mp4`` (PyAV, H.264).

    Scalars, hyperparameters and histograms are not its job: they are appended to
    ``log_dir/<exp_name>.jsonl`` so nothing logged to it is lost. Used by
    :class:`torchrl.record.VideoRecorder` in :func:`jopat_rl.evaluation.evaluate`.

    Args:
        exp_name: the experiment name (the name of the jsonl file).
        log_dir: the folder the videos are written to (created).
        fps: frame rate of the written videos.
    """

    def __init__(self, exp_name: str, log_dir: str | os.PathLike, fps: int = 30):
        self.fps = int(fps)
        self.files: list[Path] = []
        super().__init__(exp_name=exp_name, log_dir=str(log_dir))

    def _create_experiment(self) -> Path:
        path = Path(self.log_dir)
        path.mkdir(parents=True, exist_ok=True)
        return path

    def _append(self, record: dict) -> None:
        with open(self.experiment / f"{self.exp_name}.jsonl", "a") as f:
            f.write(json.dumps(record, default=str) + "\n")

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self._append({"scalar": name, "value": float(value), "step": step})

    def log_hparams(self, cfg) -> None:
        self._append({"hparams": dict(cfg)})

    def log_histogram(self, name: str, data: Sequence, **kwargs) -> None:
        self._append({"histogram": name, "data": torch.as_tensor(data).tolist()})

    def log_video(self, name: str, video: torch.Tensor, step: int | None = None, **kwargs) -> None:
        """``video``: uint8 ``[..., T, C, H, W]`` (leading dims are concatenated in time)."""
        from jopat_rl.data.video import encode_video

        frames = video.reshape(-1, *video.shape[-3:])  # [T, C, H, W]
        frames = frames.permute(0, 2, 3, 1).contiguous().to(torch.uint8).cpu().numpy()
        if frames.shape[-1] == 1:
            frames = frames.repeat(3, axis=-1)
        path = self.experiment / f"{name.replace('/', '_')}.mp4"
        encode_video(path, frames, self.fps)
        self.files.append(path)

    def __repr__(self) -> str:
        return f"MP4Logger(exp_name={self.exp_name!r}, log_dir={str(self.log_dir)!r}, fps={self.fps})"

"""Data-parallel training with ``torchrun`` + ``DistributedDataParallel`` (NCCL on GPUs, gloo on CPUs).

``torchrun --nproc_per_node=2 -m recipes.pretrain.main ...`` sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK`` and the rendezvous variables; :func:`init_distributed` reads them and starts the
process group (``backend="auto"``: NCCL if CUDA is available, else gloo, so the same recipe
runs as 2 CPU processes). Without those variables it is a no-op and the run is single-process.

JOPAT's loss calls ``encode_observation`` and ``denoise`` on the world model, not its
``forward``, and DDP only synchronises gradients of modules whose ``forward`` it wraps. So the
object wrapped in DDP is a :class:`LossWrapper` (loss module -> summed loss), and every rank
calls it once per step. ``find_unused_parameters=True`` because action-free batches leave the
action branch without gradient (the ``tau_a`` embedding is detached by design).

Global batch = ``world_size x per-rank batch``; each rank draws its own sub-batch (its
replay-buffer sampling and diffusion noise are seeded with ``seed + rank``). DDP averages the
gradients, which equals the gradient of the mean loss over the global batch when every rank
has the same number of valid (unmasked) entries - exact for full windows, an approximation
with padding masks, as in every DDP setup with masked means.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["DistInfo", "init_distributed", "cleanup_distributed", "LossWrapper", "wrap_ddp", "all_reduce_mean"]


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(backend: str = "auto") -> DistInfo:
    """Start the process group from torchrun's environment; single process if it is absent."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if backend == "auto":
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend not in ("nccl", "gloo"):
        raise ValueError(f"distributed backend must be 'auto', 'nccl' or 'gloo', got {backend!r}")
    if backend == "nccl":
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return DistInfo(rank, world, local, backend)


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


class LossWrapper(nn.Module):
    """``forward(batch) -> (total, terms)``: the sum of the ``loss_*`` entries and all detached terms.

    The module DDP wraps, so that a call of its ``forward`` covers the whole world model.
    """

    def __init__(self, loss_module: nn.Module):
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch):
        out = self.loss_module(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        terms = {k: v.detach() for k, v in out.items()}
        return total, terms


def wrap_ddp(module: nn.Module, info: DistInfo) -> nn.Module:
    if not info.enabled:
        return module
    device_ids = [info.local_rank] if info.backend == "nccl" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=device_ids, find_unused_parameters=True)


def all_reduce_mean(values: dict[str, float], info: DistInfo) -> dict[str, float]:
    """Average scalar metrics over ranks (for logging)."""
    if not info.enabled or not values:
        return values
    names = sorted(values)
    t = torch.tensor([float(values[k]) for k in names], dtype=torch.float64)
    if info.backend == "nccl":
        t = t.cuda()
    dist.all_reduce(t)
    t /= info.world_size
    return dict(zip(names, t.cpu().tolist()))


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside a ``DistributedDataParallel`` wrapper (or ``model`` itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model

"""Training infrastructure: EMA, LR schedules, checkpoints, seeding, DDP and the training loop.
Recipe glue (data builders, reports, config checks) lives in ``recipes/common``.

One concept per module:

* :mod:`.ema`          EMA of the weights (decay and warm-up documented there)
* :mod:`.schedules`    constant / cosine LR with linear warmup
* :mod:`.checkpoint`   atomic, rotating checkpoints and exact resume
* :mod:`.seeding`      seeds and RNG states
* :mod:`.distributed`  torchrun + DistributedDataParallel (NCCL on CUDA / gloo), ``no_sync`` micro-steps
* :mod:`.trainer`      the loop (:func:`train`), its optimiser (:func:`make_optimizer`); global batch sizes
  and gradient accumulation
* :mod:`.speed`        how a step runs: precision, AdamW implementation, compilation
"""

from jopat_rl.training.checkpoint import CheckpointManager, load_world_model
from jopat_rl.training.distributed import (
    DistInfo,
    LossWrapper,
    cleanup_distributed,
    ddp_device_ids,
    init_distributed,
    no_sync_unless,
    wrap_ddp,
)
from jopat_rl.training.ema import EMA, ema_decay_at
from jopat_rl.training.schedules import lr_multiplier, make_lr_schedule
from jopat_rl.training.seeding import get_rng_state, seed_everything, set_rng_state
from jopat_rl.training.trainer import TrainConfig, TrainResult, make_optimizer, train

__all__ = [
    "CheckpointManager", "load_world_model",
    "DistInfo", "LossWrapper", "cleanup_distributed", "ddp_device_ids", "init_distributed", "no_sync_unless", "wrap_ddp",
    "EMA", "ema_decay_at", "lr_multiplier", "make_lr_schedule",
    "get_rng_state", "seed_everything", "set_rng_state",
    "TrainConfig", "TrainResult", "make_optimizer", "train",
]

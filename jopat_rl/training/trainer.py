"""The JOPAT training loop shared by every recipe: AdamW, LR schedule, grad clipping, EMA,
torchrl logging and ``timeit``, tqdm, periodic atomic checkpoints and exact resume, DDP.

:func:`train` takes a world model and a ``sample_batch()`` callable (e.g. a torchrl replay
buffer's ``sample``), runs ``cfg.steps`` optimizer steps of :class:`~jopat_rl.objectives.JOPATLoss`
(the sum of its ``loss_*`` terms) and returns a :class:`TrainResult`. If ``run_dir/checkpoints``
already holds a checkpoint and ``cfg.resume`` is true, training continues from it: weights,
EMA, optimizer, LR schedule, RNG states and the loss history are restored, so on the CPU with
a fixed seed the resumed run produces exactly the losses of an uninterrupted one
(``tests/test_training_resume.py`` kills a run with ``SIGKILL`` and checks this).

How a step runs is set by ``TrainConfig.precision`` (fp32, bf16 autocast or ``auto``),
``adamw_impl`` (fused by default) and ``compile`` (:mod:`jopat_rl.training.speed`).

Batches: ``TrainConfig.batch_size`` is the global batch of one optimizer step. Each process
draws ``grad_accumulation`` micro-batches of :meth:`TrainConfig.micro_batch_size` samples per
step and adds up their gradients, each micro-batch loss divided by ``grad_accumulation``; DDP
then averages over the processes, so the update is the one of the mean loss over the whole
global batch (exactly, for losses that are means over equally many valid entries per sample).

Devices: the loop follows the model. ``train`` never moves the model (the caller puts it on its
device); every sampled batch is moved to the model's device, the EMA copy and the optimizer
state are created there, and the loop creates no tensor of its own elsewhere.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import torch
from torch import nn
from torchrl._utils import timeit

from jopat_rl.objectives import JOPATLoss
from jopat_rl.training.checkpoint import CheckpointManager
from jopat_rl.training.distributed import DistInfo, LossWrapper, all_reduce_mean, no_sync_unless, wrap_ddp
from jopat_rl.training.ema import EMA
from jopat_rl.training.history import LossHistory
from jopat_rl.training.schedules import SCHEDULES, make_lr_schedule
from jopat_rl.training.seeding import seed_everything
from jopat_rl.training.speed import ADAMW_IMPLS, PRECISIONS, autocast, autocast_dtype, compiled_dit, make_adamw

__all__ = ["TrainConfig", "TrainResult", "make_optimizer", "train", "batch_to_device"]

# The paper's optimisation (appendix, tab:hyperparams), shared by pretraining and finetuning;
# the table gives no step count, EMA decay or gradient clipping. Read through TrainConfig.paper_*.
PAPER_OPTIMISATION = {"lr": 1e-4, "weight_decay": 1e-6, "betas": (0.9, 0.999), "warmup_steps": 1000}
PAPER_GLOBAL_BATCH = {"pretrain": 144, "finetune": 72}
PAPER_SCHEDULE = {"pretrain": "constant", "finetune": "cosine"}

# What TrainConfig.field_problems checks: the integer fields and their minimum, and the number fields with
# their bounds (lower, upper) and what the value must be.
_MIN_INT = {"steps": 1, "grad_accumulation": 1, "warmup_steps": 0, "log_every": 1, "ckpt_every": 0, "keep_last": 1}
_NUMBERS = {
    "lr": (lambda v: v > 0, lambda v: True, "a number > 0"),
    "weight_decay": (lambda v: v >= 0, lambda v: True, "a number >= 0"),
    "grad_clip": (lambda v: v >= 0, lambda v: True, "a number >= 0"),
    "ema_decay": (lambda v: v >= 0, lambda v: v < 1, "a number in [0, 1)"),
}


@dataclass
class TrainConfig:
    """Optimisation settings of one training stage: the one place they live.

    The defaults are the tiny CPU recipes' (``recipes/*/config.yaml`` set every field);
    :meth:`paper_pretrain` and :meth:`paper_finetune` give the paper's values (appendix,
    ``tab:hyperparams``).

    ``batch_size`` is the *global* batch, as in the paper: the samples behind one optimizer step,
    summed over all processes and all ``grad_accumulation`` micro-steps. So a config means the
    same run on 1, 4 or 8 GPUs. Each process builds its sampler with
    :meth:`micro_batch_size` ``(world_size)`` = ``batch_size / (world_size x grad_accumulation)``,
    which must be a whole number (else a ``ValueError`` says which numbers do not divide), and
    :func:`train` refuses a sampler that returns another size. ``grad_accumulation`` trades memory
    for time: the update stays the one of a single large batch (the mean loss over the global
    batch). ``batch_size=None`` leaves the size to the sampler (unchecked).

    Examples:
        >>> from jopat_rl.training import TrainConfig
        >>> tc = TrainConfig.paper_pretrain()
        >>> tc.lr, tc.weight_decay, tc.betas, tc.batch_size, tc.schedule, tc.warmup_steps
        (0.0001, 1e-06, (0.9, 0.999), 144, 'constant', 1000)
        >>> ft = TrainConfig.paper_finetune(steps=10_000)
        >>> ft.batch_size, ft.micro_batch_size(world_size=8)  # 8 GPUs x 9 = 72
        (72, 9)
        >>> TrainConfig.paper_finetune(grad_accumulation=2).micro_batch_size(world_size=4)  # 4 x 2 x 9 = 72
        9
    """

    steps: int = 1000
    batch_size: int | None = None  # GLOBAL (all processes x micro-steps); None: whatever the sampler returns
    grad_accumulation: int = 1  # micro-batches per optimizer step and process (gradients added up)
    lr: float = 1e-3
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.9, 0.999)
    schedule: str = "cosine"  # "constant" (paper pretraining) or "cosine" (paper finetuning)
    warmup_steps: int = 50
    min_lr_ratio: float = 0.0
    grad_clip: float = 1.0  # max global grad norm; 0 disables clipping
    ema_decay: float = 0.999
    log_every: int = 10
    ckpt_every: int = 0  # 0: a checkpoint at the end only
    keep_last: int = 2
    seed: int = 0
    resume: bool = True
    # How a step runs (jopat_rl/training/speed.py; measured in docs/performance.md):
    precision: str = "fp32"  # "fp32", "bf16" (autocast of forward + loss) or "auto" (bf16 where native)
    adamw_impl: str = "fused"  # "fused", "foreach" or "for_loop" (the last two: bitwise equal)
    compile: bool = False  # torch.compile the DiT while training (compile time: tens of seconds)

    @classmethod
    def paper_pretrain(cls, **overrides) -> TrainConfig:
        """Action-free pretraining as in the paper: AdamW lr 1e-4, weight decay 1e-6, betas (0.9, 0.999),
        global batch 144 (whatever the number of processes), constant LR after 1000 warmup steps."""
        return cls._paper("pretrain", overrides)

    @classmethod
    def paper_finetune(cls, **overrides) -> TrainConfig:
        """Finetuning as in the paper: as :meth:`paper_pretrain`, with global batch 72 and a cosine schedule."""
        return cls._paper("finetune", overrides)

    @classmethod
    def _paper(cls, stage: str, overrides: dict) -> TrainConfig:
        if "world_size" in overrides:  # the presets took it when batch_size was per process
            raise TypeError(f"paper_{stage}() takes no world_size: batch_size is the global batch "
                            f"({PAPER_GLOBAL_BATCH[stage]}); use .micro_batch_size(world_size) for the per-process one")
        d = {**PAPER_OPTIMISATION, "batch_size": PAPER_GLOBAL_BATCH[stage], "schedule": PAPER_SCHEDULE[stage],
             **overrides}
        return cls.from_mapping(d, where=f"paper {stage}")

    def micro_batch_size(self, world_size: int = 1) -> int | None:
        """Samples per micro-step and process: ``batch_size / (world_size x grad_accumulation)``, the
        size each process's sampler must be built with; ``None`` when ``batch_size`` is ``None``.

        Raises ``ValueError`` when the global batch does not split evenly."""
        if isinstance(world_size, bool) or not isinstance(world_size, int) or world_size < 1:
            raise ValueError(f"world_size={world_size!r} must be an integer >= 1")
        if self.batch_size is None:
            return None
        parts = world_size * self.grad_accumulation
        if self.batch_size % parts:
            raise ValueError(f"batch_size={self.batch_size} (the global batch) must split evenly over world_size="
                             f"{world_size} x grad_accumulation={self.grad_accumulation} = {parts} micro-batches, "
                             f"but {self.batch_size} % {parts} = {self.batch_size % parts}; choose a batch_size "
                             f"that is a multiple of {parts}, or another grad_accumulation")
        return self.batch_size // parts

    def field_problems(self):
        """``(field, value, what it must be)`` for every field with a wrong type or value, e.g.
        ``("steps", -5, "an integer >= 1")``: :meth:`problems` writes them as ``steps=-5 must be an integer >= 1``,
        the recipes' config check as ``pretrain.steps: expected an integer >= 1, got -5``."""
        def is_int(v):
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool)

        for name, lo in _MIN_INT.items():
            v = getattr(self, name)
            if not is_int(v) or v < lo:
                yield name, v, f"an integer >= {lo}"
        if self.batch_size is not None and (not is_int(self.batch_size) or self.batch_size < 1):
            yield "batch_size", self.batch_size, "an integer >= 1 (or None)"
        for name, (lo, hi, text) in _NUMBERS.items():
            v = getattr(self, name)
            if not is_num(v) or not lo(v) or not hi(v):
                yield name, v, text
        b = self.betas
        if not (isinstance(b, (tuple, list)) and len(b) == 2 and all(is_num(x) and 0 <= x < 1 for x in b)):
            yield "betas", b, "two numbers in [0, 1)"
        for name, choices in (("schedule", SCHEDULES), ("precision", PRECISIONS), ("adamw_impl", ADAMW_IMPLS)):
            if getattr(self, name) not in choices:
                yield name, getattr(self, name), f"one of {list(choices)}"
        if not isinstance(self.compile, bool):
            yield "compile", self.compile, "true or false"

    def problems(self):
        """Every problem of these settings, one sentence each (:meth:`validate` raises them)."""
        wrong = set()
        for name, value, what in self.field_problems():
            wrong.add(name)
            yield f"{name}={value!r} must be {what}"
        if not {"batch_size", "grad_accumulation"} & wrong and self.batch_size is not None \
                and self.batch_size % self.grad_accumulation:
            yield (f"batch_size={self.batch_size} (the global batch) must be a multiple of grad_accumulation="
                   f"{self.grad_accumulation} (and of grad_accumulation x world_size under DDP)")

    def validate(self, where: str = "train") -> TrainConfig:
        errors = list(self.problems())
        if errors:
            raise ValueError(f"invalid {where} settings:\n  - " + "\n  - ".join(errors))
        return self

    @classmethod
    def from_mapping(cls, d, where: str = "train") -> TrainConfig:
        names = set(cls.__dataclass_fields__)
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"{where}: unknown settings {sorted(unknown)}; known: {sorted(names)}")
        d = dict(d)
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        return cls(**d).validate(where)


@dataclass
class TrainResult:
    model: nn.Module
    ema: EMA
    history: LossHistory = field(default_factory=LossHistory)  # a sequence of per-step dicts
    seconds: float = 0.0
    resumed_from: int | None = None
    checkpoint: Path | None = None

    @property
    def sampling_model(self) -> nn.Module:
        """The EMA model (what evaluation and sampling should use)."""
        return self.ema.module


def step_scalars(total: torch.Tensor, terms: dict[str, torch.Tensor]) -> dict[str, float]:
    """``{"loss": total, **terms}`` as Python floats through one ``tolist()``: one host sync per
    step instead of one per value (each ``float(t)`` waits for the device)."""
    names = ["loss", *terms]
    values = torch.stack([total.detach().float(), *(v.detach().float().reshape(()) for v in terms.values())])
    return dict(zip(names, values.tolist()))


def mean_scalars(parts: list[dict[str, float]]) -> dict[str, float]:
    """The per-key mean of the micro-steps' scalars (a key missing from a micro-step is not counted):
    what one step over their concatenated batch would log, for the losses that are means.

    Examples:
        >>> mean_scalars([{"loss": 1.0, "loss_action": 0.5}, {"loss": 3.0}])
        {'loss': 2.0, 'loss_action': 0.5}
    """
    keys = list(dict.fromkeys(k for p in parts for k in p))
    return {k: sum(p[k] for p in parts if k in p) / sum(k in p for p in parts) for k in keys}


def batch_to_device(batch, device: torch.device):
    """``batch`` (a TensorDict) on ``device``; the batch itself when it is already there.

    The copy to a GPU is ``non_blocking``: from pinned host memory it overlaps with the work
    already queued on the GPU, from pageable memory it is an ordinary copy. Pinning pays where
    the batch is assembled off the critical path, i.e. in the sampler (torchrl's
    ``ReplayBuffer(pin_memory=True, prefetch=n)`` pins in its prefetch thread); pinning here, at
    the point of use, would add one more host copy per step. Copies *to* the CPU stay blocking:
    a non-blocking device-to-host copy could be read before it lands.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.zeros(2, 3)}, batch_size=[2])
        >>> batch_to_device(td, torch.device("cpu"))["x"].device
        device(type='cpu')
    """
    device = torch.device(device)
    if batch.device == device:
        return batch
    return batch.to(device, non_blocking=device.type == "cuda")


def make_optimizer(model: nn.Module, cfg: TrainConfig):
    """``(optimizer, lr_schedule)`` of one stage: AdamW (``cfg.adamw_impl``) over ``model``'s trainable
    parameters with ``cfg.lr``, ``weight_decay`` and ``betas``, and the warmup + constant / cosine schedule
    (:func:`~jopat_rl.training.schedules.make_lr_schedule`) over ``cfg.steps``; what :func:`train` builds
    when it is given none.

    Examples:
        >>> import torch
        >>> from jopat_rl.training import TrainConfig, make_optimizer
        >>> opt, sched = make_optimizer(torch.nn.Linear(2, 2), TrainConfig(steps=10, lr=1e-3, warmup_steps=0))
        >>> type(opt).__name__, opt.param_groups[0]["lr"]
        ('AdamW', 0.001)
    """
    params = [p for p in model.parameters() if p.requires_grad]
    opt = make_adamw(params, cfg.adamw_impl, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=tuple(cfg.betas))
    return opt, make_lr_schedule(opt, cfg.schedule, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)


@dataclass
class _Loop:
    """What one run of :func:`train` holds while it steps (built once by :func:`train`)."""

    name: str
    cfg: TrainConfig
    model: nn.Module
    params: list
    loss_fn: nn.Module
    opt: torch.optim.Optimizer
    sched: object
    ema: EMA
    sample_batch: Callable[[], object]
    micro: int | None
    amp_dtype: object
    device: torch.device
    dist_info: DistInfo
    logger: object = None


def _resume(loop: _Loop, mgr: CheckpointManager) -> tuple[int, int | None, LossHistory]:
    """``(first step, resumed-from step or None, history)``: the latest checkpoint restored when ``cfg.resume``."""
    cfg, dist_info = loop.cfg, loop.dist_info
    if not (cfg.resume and mgr.latest() is not None):
        return 0, None, LossHistory()
    payload = mgr.load(model=loop.model, optimizer=loop.opt, lr_schedule=loop.sched, ema=loop.ema)
    start = int(payload["step"])
    history = LossHistory.from_state(payload["extra"].get("history", []))
    if dist_info.enabled:  # every rank resumes with its own stream, derived from the step
        seed_everything(cfg.seed + dist_info.rank + 7919 * start)
    if dist_info.is_main:
        print(f"[{loop.name}] resumed from {mgr.latest()} at step {start}")
    return start, start, history


def _micro_step(loop: _Loop, step: int, micro_step: int) -> tuple[dict[str, float], float | None]:
    """One micro-batch: sample, forward, backward; on the step's last micro-step also clip, step the
    optimizer, the schedule and the EMA. Returns the micro-step's scalars and (last only) the grad norm."""
    name, cfg, accum = loop.name, loop.cfg, loop.cfg.grad_accumulation
    last = micro_step == accum - 1
    with timeit(f"{name}/sample"):
        batch = loop.sample_batch()
    if loop.micro is not None and batch.numel() != loop.micro:
        raise ValueError(
            f"[{name}] step {step}: the sampler returned {batch.numel()} samples, but the per-process "
            f"micro-batch is {loop.micro} (batch_size={cfg.batch_size} global / (world_size="
            f"{loop.dist_info.world_size} x grad_accumulation={accum})); build the sampler with "
            f"TrainConfig.micro_batch_size(world_size)")
    batch = batch_to_device(batch, loop.device)
    gnorm = None
    # all but the last micro-step only add up gradients locally: one all-reduce per step
    with no_sync_unless(loop.loss_fn, last):
        with timeit(f"{name}/forward"), autocast(loop.device, loop.amp_dtype):
            total, terms = loop.loss_fn(batch)
        values = step_scalars(total, terms)  # the micro-step's one host sync before its backward
        if not math.isfinite(values["loss"]):
            where = f"step {step}" + (f" micro-step {micro_step}" if accum > 1 else "")
            raise FloatingPointError(f"[{name}] {where}: loss is {values['loss']}; terms "
                                     f"{ {k: v for k, v in values.items() if k != 'loss'} }")
        with timeit(f"{name}/backward"):
            # The mean over the step's micro-batches: its gradient is the large batch's.
            # (accum == 1 backpropagates the loss itself: bitwise the runs before accumulation.)
            (total if accum == 1 else total / accum).backward()
            if last:
                gnorm = float(torch.nn.utils.clip_grad_norm_(loop.params, cfg.grad_clip)) if cfg.grad_clip > 0 else 0.0
                loop.opt.step()
                loop.sched.step()
                loop.ema.update(loop.model)
    return values, gnorm


def _optimizer_step(loop: _Loop, step: int) -> dict[str, float]:
    """One optimizer step over ``grad_accumulation`` micro-batches: the logged row (averaged over processes)."""
    lr = loop.opt.param_groups[0]["lr"]
    loop.opt.zero_grad(set_to_none=True)
    parts: list[dict[str, float]] = []  # the micro-steps' scalars
    for micro_step in range(loop.cfg.grad_accumulation):
        values, gnorm = _micro_step(loop, step, micro_step)
        parts.append(values)
    values = parts[0] if loop.cfg.grad_accumulation == 1 else mean_scalars(parts)
    row = {"step": step + 1, "loss": values.pop("loss"), "lr": lr, "grad_norm": gnorm} | values
    return all_reduce_mean(row, loop.dist_info) | {"step": step + 1}


def _log(loop: _Loop, row: dict[str, float], bar) -> None:
    """The progress bar and the logger's scalars (and ``timeit`` timings) of a logged step."""
    step = row["step"]
    bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{row['lr']:.1e}")
    if loop.logger is not None:
        for k, v in row.items():
            if k != "step" and math.isfinite(v):
                loop.logger.log_scalar(f"{loop.name}/{k}", v, step=step)
        for k, v in timeit.todict(percall=True).items():
            loop.logger.log_scalar(f"{loop.name}/time/{k.split('/')[-1]}_s", float(v), step=step)


def train(model: nn.Module, sample_batch: Callable[[], object], cfg: TrainConfig, run_dir: str | os.PathLike, *,
          name: str = "train", logger=None, dist_info: DistInfo = DistInfo(), recipe_config: dict | None = None,
          progress: bool = True, loss_module: nn.Module | None = None, optimizer: torch.optim.Optimizer | None = None,
          lr_schedule=None) -> TrainResult:
    """Train ``model`` for ``cfg.steps`` steps on batches from ``sample_batch()`` (see module docstring).

    Checkpoints go to ``run_dir/checkpoints`` (written by rank 0). ``loss_module`` defaults to
    ``JOPATLoss(model)``, ``optimizer`` and ``lr_schedule`` to :func:`make_optimizer` ``(model, cfg)``
    (give both or neither). ``sample_batch()`` must return :meth:`TrainConfig.micro_batch_size`
    ``(dist_info.world_size)`` samples (when ``cfg.batch_size`` is set); it is called
    ``cfg.grad_accumulation`` times per step. After the last step the parameters' ``.grad`` hold
    that step's (accumulated, clipped) gradients.
    """
    from tqdm.auto import tqdm

    cfg.validate(name)
    if (optimizer is None) != (lr_schedule is None):
        raise ValueError(f"[{name}] give both optimizer and lr_schedule (make_optimizer(model, cfg)) or neither")
    micro = cfg.micro_batch_size(dist_info.world_size)  # refuses a global batch that does not split, before any work
    run_dir = Path(run_dir)
    seed_everything(cfg.seed + dist_info.rank)
    params = [p for p in model.parameters() if p.requires_grad]
    device = params[0].device
    opt, sched = (optimizer, lr_schedule) if optimizer is not None else make_optimizer(model, cfg)
    loop = _Loop(name, cfg, model, params, None, opt, sched, EMA(model, cfg.ema_decay), sample_batch, micro,
                 autocast_dtype(cfg.precision, device), device, dist_info, logger)
    mgr = CheckpointManager(run_dir / "checkpoints", keep_last=cfg.keep_last)
    start, resumed, history = _resume(loop, mgr)
    loop.loss_fn = wrap_ddp(LossWrapper(loss_module if loss_module is not None else JOPATLoss(model)), dist_info)
    model.train()

    def checkpoint(step: int) -> Path | None:
        if not dist_info.is_main:
            return None
        return mgr.save(step, model, opt, sched, loop.ema, recipe_config=recipe_config,
                        extra={"history": history.state(), "train_config": asdict(cfg), "name": name})

    t0 = time.perf_counter()
    bar = tqdm(range(start, cfg.steps), desc=name, unit="step", disable=not (progress and dist_info.is_main),
               initial=start, total=cfg.steps, mininterval=2.0)
    with compiled_dit(model, cfg.compile):
        for step in bar:
            row = _optimizer_step(loop, step)
            history.append(row)
            if dist_info.is_main and ((step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps):
                _log(loop, row, bar)
            if cfg.ckpt_every and (step + 1) % cfg.ckpt_every == 0 and step + 1 < cfg.steps:
                checkpoint(step + 1)
    seconds = time.perf_counter() - t0
    last_ckpt = checkpoint(cfg.steps) if start < cfg.steps or mgr.latest() is None else mgr.latest()
    bar.close()
    model.eval()
    if dist_info.is_main:
        (run_dir / f"{name}_history.json").write_text(json.dumps(history.to_list()))
    return TrainResult(model, loop.ema, history, seconds, resumed, last_ckpt)

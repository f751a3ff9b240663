"""Atomic, rotating training checkpoints with everything an exact resume needs.

A checkpoint ``ckpt_<step:08d>.pt`` in the run's ``checkpoints/`` folder holds:

* ``model``     trainable weights *and buffers* of the world model (the action/state
  normaliser statistics are buffers, so they are in here), without the frozen target encoder;
* ``ema``       the EMA model's state (same layout) and its update count;
* ``optimizer`` and ``lr_schedule`` state dicts;
* ``rng``       python / numpy / torch (and CUDA) generator states (:mod:`.seeding`);
* ``config``    the :class:`~jopat_rl.JOPATConfig` as a dict, plus the recipe's config;
* ``step``      optimizer steps taken, and ``extra`` (e.g. the loss history).

Everything in it is tensors and plain data (dict, list, tuple, str, int, float, bool, None), checked
before writing, so that it loads with ``torch.load(weights_only=True)``
(:func:`~jopat_rl.checkpoint_io.read_checkpoint`): resuming from a checkpoint cannot run code, and a
file that needs pickle is refused (:class:`~jopat_rl.checkpoint_io.UnsafeCheckpointError`).

Writing is atomic: the payload goes to a temp file in the same folder, is flushed and
fsynced, then published with ``os.replace``; a reader (or a resume after ``SIGKILL``) sees
either the previous set of checkpoints or the new complete file, never a partial one. Leftover
``*.tmp`` files from a killed writer are ignored and cleaned. Only the newest ``keep_last``
checkpoints are kept. :meth:`CheckpointManager.latest` finds the newest complete one.

Example:
    >>> import tempfile, torch
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import JOPATWorldModel
    >>> m = JOPATWorldModel(JOPATConfig.tiny(depth=1))
    >>> opt = torch.optim.AdamW(m.parameters())
    >>> mgr = CheckpointManager(tempfile.mkdtemp(), keep_last=2)
    >>> p = mgr.save(3, m, opt)
    >>> mgr.latest().name
    'ckpt_00000003.pt'
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from jopat_rl.atomic import atomic_torch_save, sweep_stale_temps
from jopat_rl.checkpoint_io import (
    check_config,
    check_plain_data,
    check_state_matches,
    config_mismatch,
    load_state_strictly,
    read_checkpoint,
)
from jopat_rl.config import JOPATConfig
from jopat_rl.modules.world_model import FROZEN_PREFIX
from jopat_rl.training.distributed import unwrap_model
from jopat_rl.training.seeding import get_rng_state, set_rng_state

__all__ = ["CheckpointManager", "load_world_model", "init_from_checkpoint", "ActionDimMismatch", "read_init_source", "InitReport",
           "REINIT_GROUPS"]

_NAME = re.compile(r"^ckpt_(\d{8})\.pt$")


def _model_state(model: nn.Module) -> dict:
    return {k: v for k, v in unwrap_model(model).state_dict().items() if not k.startswith(FROZEN_PREFIX)}


def _load_model_state(model: nn.Module, state: dict, where: str) -> None:
    load_state_strictly(unwrap_model(model), state, where, ignore_prefix=FROZEN_PREFIX)


class CheckpointManager:
    """Saves, lists, rotates and restores checkpoints in ``directory``."""

    def __init__(self, directory: str | os.PathLike, keep_last: int = 3):
        if keep_last < 1:
            raise ValueError(f"keep_last must be >= 1, got {keep_last}")
        self.directory = Path(directory)
        self.keep_last = int(keep_last)

    def checkpoints(self) -> list[Path]:
        if not self.directory.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in self.directory.iterdir() if (m := _NAME.match(p.name))]
        return [p for _, p in sorted(found)]

    def latest(self) -> Path | None:
        ckpts = self.checkpoints()
        return ckpts[-1] if ckpts else None

    def save(self, step: int, model: nn.Module, optimizer: torch.optim.Optimizer | None = None,
             lr_schedule=None, ema=None, recipe_config: dict | None = None, extra: dict | None = None) -> Path:
        base = unwrap_model(model)
        payload = {
            "step": int(step),
            "config": base.cfg.to_dict() if hasattr(base, "cfg") else None,
            "recipe_config": recipe_config,
            "model": _model_state(base),
            "ema": None if ema is None else {"state": _model_state(ema.module), "num_updates": ema.num_updates,
                                             "decay": ema.decay},
            "optimizer": None if optimizer is None else optimizer.state_dict(),
            "lr_schedule": None if lr_schedule is None else lr_schedule.state_dict(),
            "rng": get_rng_state(),
            "extra": extra or {},
        }
        check_plain_data(payload, f"checkpoint of step {step}")  # what weights_only=True will read back
        path = atomic_torch_save(payload, self.directory / f"ckpt_{int(step):08d}.pt")
        self._rotate()
        return path

    def _rotate(self) -> None:
        for p in self.checkpoints()[: -self.keep_last]:
            p.unlink(missing_ok=True)
        # temp files of a writer that was killed (their names hold no pid); ours are renamed before we get here
        sweep_stale_temps(self.directory, ".ckpt_*.tmp", owner=lambda p: None)

    def load(self, path: str | os.PathLike | None = None, model: nn.Module | None = None,
             optimizer: torch.optim.Optimizer | None = None, lr_schedule=None, ema=None,
             restore_rng: bool = True) -> dict:
        """Restore into the given objects; returns the payload (``step``, ``extra`` ...)."""
        path = Path(path) if path is not None else self.latest()
        if path is None or not path.is_file():
            raise FileNotFoundError(f"no checkpoint to resume from in {self.directory}")
        payload = read_checkpoint(path)
        if model is not None:
            base = unwrap_model(model)
            if hasattr(base, "cfg"):
                check_config(payload.get("config"), base.cfg.to_dict(), f"checkpoint {path}")
            _load_model_state(model, payload["model"], str(path))
        if ema is not None and payload.get("ema") is not None:
            _load_model_state(ema.module, payload["ema"]["state"], f"{path} (ema)")
            ema._num_updates.fill_(payload["ema"]["num_updates"])
        if optimizer is not None and payload.get("optimizer") is not None:
            optimizer.load_state_dict(payload["optimizer"])
        if lr_schedule is not None and payload.get("lr_schedule") is not None:
            lr_schedule.load_state_dict(payload["lr_schedule"])
        if restore_rng:
            set_rng_state(payload["rng"])
        return payload


def load_world_model(path: str | os.PathLike, use_ema: bool = True, **config_overrides):
    """A :class:`~jopat_rl.modules.JOPATWorldModel` from a training checkpoint (EMA weights by default),
    a ``JOPATWorldModel.save`` file or a ``JOPATWorldModel.save_pretrained`` directory."""
    from jopat_rl.modules import JOPATWorldModel

    path = Path(path)
    if path.is_dir():
        return JOPATWorldModel.from_pretrained(path, **config_overrides).eval()
    payload = read_checkpoint(path)
    if "state_dict" in payload and "model" not in payload:  # JOPATWorldModel.save format
        return JOPATWorldModel.load(path, **config_overrides)
    missing = [k for k in ("config", "model") if k not in payload]
    if missing:
        raise ValueError(f"{path}: not a JOPAT checkpoint: keys {missing} are missing (found {sorted(payload)[:8]}); "
                         f"expected a file written by jopat_rl.training.train or JOPATWorldModel.save")
    cfg = JOPATConfig.from_dict({**payload["config"], **config_overrides})
    model = JOPATWorldModel(cfg)
    state = payload["ema"]["state"] if use_ema and payload.get("ema") else payload["model"]
    _load_model_state(model, state, str(path))
    return model.eval()


# The layers a finetune may re-initialise instead of loading (``init_from_reinit`` in the recipes).
# "action": everything whose shape or meaning follows the robot's action space, i.e. the action
# token's input MLP, the action output head and the action normaliser (DROID -> LIBERO: another
# robot, another 7-d action). "task": the task encoder (a checkpoint trained on other task strings).
REINIT_GROUPS = {
    "action": ("action_in.", "action_head.", "action_norm."),
    "task": ("obs_encoder.task_encoder.",),
}
_REINIT_FIELDS = {"action": {"action_dim"}, "task": {"task_conditioning", "task_names"}}
# The observation encoder's fusion layer reads [image features, state features, task features]:
# adding a task encoder widens its input by the task vector, appended last.
_FUSION_WEIGHT = "obs_encoder.proj.0.weight"


@dataclass
class InitReport:
    """What :func:`init_from_checkpoint` did: loaded keys, freshly initialised keys, widened layers."""

    source: str
    loaded: list[str] = field(default_factory=list)
    reinitialised: list[str] = field(default_factory=list)  # in the checkpoint, but not loaded (init_from_reinit)
    added: list[str] = field(default_factory=list)  # not in the checkpoint: the new task encoder
    widened: dict[str, tuple[list[int], list[int]]] = field(default_factory=dict)  # key: (checkpoint, model) shape

    def lines(self) -> list[str]:
        out = [f"init_from={self.source}: loaded {len(self.loaded)} tensors strictly"]
        if self.reinitialised:
            out.append(f"  re-initialised (init_from_reinit, not loaded): {self.reinitialised}")
        if self.added:
            out.append(f"  fresh task encoder (the checkpoint had task_conditioning='none'): {self.added}")
        for k, (a, b) in self.widened.items():
            out.append(f"  {k}: checkpoint columns {a} copied into {b}; the task's columns start at zero, "
                       f"so the model's output starts as the checkpoint's")
        return out


def read_init_source(path: str | os.PathLike) -> dict:
    """The payload of a training checkpoint or ``save`` file, or ``{"config", "state_dict", "frozen"}`` of a
    ``save_pretrained`` directory: what :func:`init_from_checkpoint` reads."""
    if Path(path).is_dir():
        from jopat_rl.model_directory import read_pretrained

        return read_pretrained(path)
    return read_checkpoint(path)


class ActionDimMismatch(ValueError):
    """:func:`init_from_checkpoint` of a checkpoint for another action size, without ``reinit=["action"]``
    (``checkpoint`` and ``model``: the two ``action_dim`` values), so that a caller can say where its own
    value came from."""

    def __init__(self, checkpoint: int, model: int, message: str):
        super().__init__(message)
        self.checkpoint, self.model = checkpoint, model


def init_from_checkpoint(model: nn.Module, path: str | os.PathLike, *, reinit=(), use_ema: bool = True) -> InitReport:
    """Initialise ``model`` (a fresh :class:`~jopat_rl.modules.JOPATWorldModel`) for finetuning from a checkpoint.

    ``path`` is a training checkpoint, a ``JOPATWorldModel.save`` file or a ``save_pretrained`` directory
    (whose recorded frozen target encoder must match ``model``'s). Everything loads strictly: a missing or
    unexpected key, a shape or an architectural config field that differs is an error naming it, and then
    nothing is loaded. Two exceptions, both logged in the
    returned :class:`InitReport`:

    * ``reinit`` names groups of :data:`REINIT_GROUPS` that keep the model's fresh initialisation
      instead: ``["action"]`` re-initialises ``action_in``, ``action_head`` and ``action_norm`` (another
      robot's action space, e.g. DROID -> LIBERO; ``action_dim`` may then differ), ``["task"]`` the task
      encoder (``task_names`` may then differ).
    * A checkpoint without task conditioning (``task_conditioning='none'``) finetuned with a
      task-conditioned model gets a fresh task encoder. The fusion layer ``obs_encoder.proj.0`` gets the
      checkpoint's weights for the image/state features and zero weights for the new task features, so
      the finetuned model starts out computing exactly what the checkpoint computed.

    torch has no partial, shape-changing ``load_state_dict``, hence this function.

    Example:
        >>> import tempfile, torch
        >>> from jopat_rl import JOPATConfig
        >>> from jopat_rl.modules import JOPATWorldModel
        >>> path = tempfile.mkdtemp() + "/m.pt"
        >>> JOPATWorldModel(JOPATConfig.tiny(depth=1, action_dim=7)).save(path)
        >>> m = JOPATWorldModel(JOPATConfig.tiny(depth=1, action_dim=8, task_conditioning="embedding",
        ...                                      task_names=("open the drawer", "close the drawer")))
        >>> rep = init_from_checkpoint(m, path, reinit=["action"])
        >>> rep.added, len(rep.reinitialised)
        (['obs_encoder.task_encoder.embedding.weight'], 8)
    """
    unknown = [g for g in reinit if g not in REINIT_GROUPS]
    if unknown:
        raise ValueError(f"init_from_reinit: unknown groups {unknown}; expected a subset of {sorted(REINIT_GROUPS)}")
    base = unwrap_model(model)
    where = f"init_from={path}"
    payload = read_init_source(path)
    if payload.get("frozen"):  # a save_pretrained directory: its latents must be the model's
        from jopat_rl.model_directory import check_frozen

        check_frozen(payload["frozen"], base, where)
    if "state_dict" in payload and "model" not in payload:  # JOPATWorldModel.save format
        state = payload["state_dict"]
    else:
        state = payload["ema"]["state"] if use_ema and payload.get("ema") else payload["model"]
    saved = payload.get("config") or {}
    fresh_task = saved.get("task_conditioning", "none") == "none" and base.cfg.task_conditioning != "none"
    _check_init_config(saved, base.cfg.to_dict(), reinit, fresh_task, where)
    return _load_init_state(base, state, reinit, fresh_task, str(path), where)


def _check_init_config(saved: dict, own: dict, reinit, fresh_task: bool, where: str) -> None:
    """Refuse a checkpoint written for another model config (naming the fields), but for the fields the
    re-initialised groups (and a fresh task encoder) may change."""
    allowed = set().union(*(_REINIT_FIELDS[g] for g in reinit)) if reinit else set()
    if fresh_task:
        allowed |= _REINIT_FIELDS["task"]
    diff = {k: v for k, v in config_mismatch(saved, own).items() if k not in allowed}
    if "action_dim" in diff:
        a, b = diff["action_dim"]
        raise ActionDimMismatch(a, b, f"{where}: action_dim: the checkpoint has action_dim={a}, the model {b}; set "
                         f"init_from_reinit=[action] to re-initialise the action layers "
                         f"({', '.join(p.rstrip('.') for p in REINIT_GROUPS['action'])}); nothing was loaded")
    if "task_names" in diff:
        raise ValueError(f"{where}: task_names: the checkpoint's task encoder knows {len(diff['task_names'][0] or [])} "
                         f"other tasks; set init_from_reinit=[task] to re-initialise it; nothing was loaded")
    if diff:
        listed = ", ".join(f"{k}: checkpoint {a!r} vs model {b!r}" for k, (a, b) in list(diff.items())[:6])
        raise ValueError(f"{where}: the checkpoint was written for another model config ({listed}); nothing was loaded")


def _load_init_state(base: nn.Module, state: dict, reinit, fresh_task: bool, source: str, where: str) -> InitReport:
    """Load ``state`` into ``base`` strictly but for the skipped groups (which keep their initialisation)
    and the widened fusion layer of a fresh task encoder (the checkpoint's columns, zeros for the task's)."""
    skip = tuple(p for g in reinit for p in REINIT_GROUPS[g]) + (REINIT_GROUPS["task"] if fresh_task else ())
    kept = lambda k: not k.startswith(FROZEN_PREFIX) and not k.startswith(skip)  # noqa: E731
    mine = {k: v for k, v in base.state_dict().items() if not k.startswith(FROZEN_PREFIX)}
    theirs = {k: v for k, v in state.items() if not k.startswith(FROZEN_PREFIX)}
    widen = {_FUSION_WEIGHT} if fresh_task else set()
    unwidenable = [f"{k}: {list(theirs[k].shape)} vs {list(mine[k].shape)} (cannot be widened)"
                   for k in sorted(widen & set(theirs) & set(mine))
                   if theirs[k].shape[0] != mine[k].shape[0] or theirs[k].shape[1] > mine[k].shape[1]]
    load = check_state_matches(mine, theirs, where, kept, shape_exempt=widen, problems=unwidenable)
    new = {k: theirs[k] for k in load - widen}
    report = InitReport(source=source, loaded=sorted(load - widen))
    for k in widen:
        w = torch.zeros_like(mine[k])
        w[:, : theirs[k].shape[1]] = theirs[k]
        new[k] = w
        report.loaded.append(k)
        if theirs[k].shape != w.shape:
            report.widened[k] = (list(theirs[k].shape), list(w.shape))
    base.load_state_dict(new, strict=False)  # strict by the checks above; the skipped keys keep their init
    report.reinitialised = sorted(k for k in mine if k.startswith(skip) and k in theirs)
    report.added = sorted(k for k in mine if k.startswith(skip) and k not in theirs)
    return report

"""Reading checkpoints safely: no code runs, and truncated files and other configs are refused before
any weight is touched.

* **No pickle from disk.** :func:`read_checkpoint` loads with ``torch.load(weights_only=True)``:
  tensors and plain data (dict, list, tuple, str, int, float, bool, None) only. A file that needs
  anything else (a pickled object, e.g. one whose ``__reduce__`` calls ``os.system``) is refused with
  :class:`UnsafeCheckpointError` before a single object is built. The one allowance: numpy arrays of
  plain dtypes (numpy's ``_reconstruct``, ``ndarray``, ``dtype``), the numpy RNG state that training
  checkpoints held before :mod:`jopat_rl.training.seeding` stored it as a tensor; torch documents these
  globals as safe to allowlist (they build an array, they call nothing else).
* **Whole or nothing.** ``load_state_dict`` copies every tensor that fits before it reports the ones
  that do not, so a mismatched checkpoint would leave a model half-loaded. Everything here checks
  first and loads only when the whole state matches.

``python -m jopat_rl.checkpoint_io convert OLD NEW`` rewrites an old pickled checkpoint *that you
trust* as a weights-only one (:func:`convert`); it is the only place that unpickles, and only on
that explicit command.
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import sys
import zipfile

import torch
from torch import nn

# Fields that do not change the weights' meaning: loss weights, sampling and file-location settings.
NON_ARCHITECTURAL_FIELDS = frozenset({
    "lambda_action", "lambda_latent", "lambda_track", "lambda_visibility", "num_inference_steps",
    "executed_prefix", "clip_action", "clip_track", "dropout", "encoder_weights", "latent_encoder_path", "text_encoder_path",
})  # fmt: skip


def _field_defaults() -> dict:
    import dataclasses

    from jopat_rl.config import JOPATConfig

    return {f.name: f.default for f in dataclasses.fields(JOPATConfig) if f.default is not dataclasses.MISSING}


_FIELD_DEFAULTS = _field_defaults()


class UnsafeCheckpointError(ValueError):
    """A checkpoint that needs more than tensors and plain data to load: loading it could run code."""


CONVERT_HINT = ("if you wrote it yourself or trust its source, convert it once with "
                "`python -m jopat_rl.checkpoint_io convert {path} NEW.pt` (that command unpickles it) and load NEW.pt")


def _numpy_array_globals() -> list:
    """numpy's array-rebuilding globals: old checkpoints' numpy RNG state is an ndarray."""
    import numpy as np

    core = getattr(np, "_core", None) or np.core
    return [core.multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def read_checkpoint(path: str | os.PathLike) -> dict:
    """``torch.load(weights_only=True)`` that names the file when it is missing, truncated, not a
    checkpoint or unsafe (:class:`UnsafeCheckpointError`: it needs code to load; nothing was run)."""
    if os.path.isdir(path):
        raise IsADirectoryError(f"checkpoint {path} is a folder: a JOPATWorldModel.save_pretrained directory loads "
                                f"with JOPATWorldModel.from_pretrained or jopat_rl.training.load_world_model")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        with torch.serialization.safe_globals(_numpy_array_globals()):
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if "Weights only load failed" not in str(err):
            raise ValueError(f"checkpoint {path} ({os.path.getsize(path)} bytes) is truncated or corrupt and was "
                             f"not loaded: {err}") from err
        found = re.search(r"GLOBAL ([\w.]+)", str(err))
        what = f"the Python object {found.group(1)}" if found else "pickled Python objects (or it is a raw pickle)"
        raise UnsafeCheckpointError(
            f"checkpoint {path} was refused: it holds {what}, not only tensors and plain data, so loading it "
            f"could run code; nothing was loaded. jopat-rl reads checkpoints with torch.load(weights_only=True); "
            + CONVERT_HINT.format(path=path)) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError) as err:
        size = os.path.getsize(path)
        raise ValueError(f"checkpoint {path} ({size} bytes) is truncated or corrupt and was not loaded: {err}") from err
    if not isinstance(payload, dict):
        raise ValueError(f"checkpoint {path} holds a {type(payload).__name__}, not a jopat-rl checkpoint")
    return payload


_PLAIN = (str, int, float, bool, type(None))


def plain_data_problems(obj, where: str = "payload") -> list[str]:
    """Where ``obj`` holds something other than tensors and plain data (what ``weights_only=True`` loads),
    as ``"payload['extra']['x']: a PosixPath"``; empty when all is plain."""
    if isinstance(obj, torch.Tensor) or isinstance(obj, _PLAIN):
        return []
    if isinstance(obj, dict):
        out = [f"{where}: key {k!r} is a {type(k).__name__}" for k in obj if not isinstance(k, _PLAIN)]
        return out + [p for k, v in obj.items() for p in plain_data_problems(v, f"{where}[{k!r}]")]
    if type(obj) in (list, tuple):
        return [p for i, v in enumerate(obj) for p in plain_data_problems(v, f"{where}[{i}]")]
    return [f"{where}: a {type(obj).__module__}.{type(obj).__qualname__}"]


def check_plain_data(obj, what: str) -> None:
    """Refuse (before writing) a payload that ``read_checkpoint`` would refuse when reading."""
    bad = plain_data_problems(obj)
    if bad:
        raise TypeError(f"{what}: only tensors and plain data (dict, list, tuple, str, int, float, bool, None) may "
                        f"be saved, so that it loads with torch.load(weights_only=True); found {bad[:5]}")


def _to_plain(obj):
    """Old checkpoint content as plain data: numpy arrays and scalars -> tensors and numbers,
    OmegaConf containers -> dicts/lists, the old tuple RNG states -> :mod:`jopat_rl.training.seeding`'s."""
    import numpy as np

    if isinstance(obj, torch.Tensor) or isinstance(obj, _PLAIN):
        return obj
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj.astype(np.int64) if obj.dtype == np.uint32 else obj.copy())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(obj, (DictConfig, ListConfig)):
            return OmegaConf.to_container(obj, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency of the recipes only
        pass
    if isinstance(obj, dict):
        return {_to_plain(k): _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj] if isinstance(obj, list) else tuple(_to_plain(v) for v in obj)
    raise TypeError(f"cannot convert a {type(obj).__module__}.{type(obj).__qualname__} to plain data")


def convert(old: str | os.PathLike, new: str | os.PathLike) -> dict:
    """Rewrite the trusted pickled checkpoint ``old`` as ``new``, which loads with ``weights_only=True``.

    .. warning:: This **unpickles** ``old`` (``torch.load(weights_only=False)``): it runs whatever code
       the file holds. Run it only on files you wrote yourself or trust; it exists so that this is a
       deliberate, one-off command and never what a load path does.

    Training checkpoints get the current RNG state layout (:func:`jopat_rl.training.seeding.plain_rng_state`).
    """
    from jopat_rl.atomic import atomic_torch_save

    if not os.path.isfile(old):
        raise FileNotFoundError(f"checkpoint {old} does not exist")
    payload = torch.load(old, map_location="cpu", weights_only=False)  # the one, deliberate, unpickling
    if not isinstance(payload, dict):
        raise ValueError(f"checkpoint {old} holds a {type(payload).__name__}, not a jopat-rl checkpoint")
    if isinstance(payload.get("rng"), dict):
        from jopat_rl.training.seeding import plain_rng_state

        payload["rng"] = plain_rng_state(payload["rng"])
    payload = _to_plain(payload)
    check_plain_data(payload, f"convert {old}")
    atomic_torch_save(payload, new)
    read_checkpoint(new)  # proves the result loads under weights_only=True
    return payload


def config_mismatch(saved: dict | None, current: dict) -> dict[str, tuple]:
    """``{field: (saved, current)}`` for the architectural fields that differ."""
    if saved is None:
        return {}
    fields = (set(saved) | set(current)) - NON_ARCHITECTURAL_FIELDS
    norm = lambda v: tuple(v) if isinstance(v, list) else v  # noqa: E731
    # a field the saved config lacks takes its default, as JOPATConfig.from_dict gives it
    saved = {**{f: d for f, d in _FIELD_DEFAULTS.items() if f not in saved}, **saved}
    return {f: (saved.get(f), current.get(f)) for f in sorted(fields) if norm(saved.get(f)) != norm(current.get(f))}


def check_config(saved: dict | None, current: dict, where: str) -> None:
    diff = config_mismatch(saved, current)
    if diff:
        listed = ", ".join(f"{k}: checkpoint {a!r} vs model {b!r}" for k, (a, b) in list(diff.items())[:6])
        raise ValueError(f"{where} was written for another model config ({listed}); nothing was loaded")


def check_state_matches(own: dict, theirs: dict, where: str, kept=None, shape_exempt=(), problems=()) -> set[str]:
    """Raise ``ValueError`` naming every missing key, unexpected key and shape that differs between
    ``theirs`` (a checkpoint's state) and ``own`` (the model's), over the keys ``kept(k)`` selects; the keys
    in ``shape_exempt`` may differ in shape (the caller checks them and adds its findings as ``problems``).
    Returns the kept keys of ``own``, the ones to load."""
    kept = kept or (lambda k: True)
    load = {k for k in own if kept(k)}
    missing = sorted(load - set(theirs))
    unexpected = sorted(k for k in theirs if kept(k) and k not in own)
    shapes = [f"{k}: {list(theirs[k].shape)} vs {list(own[k].shape)}" for k in sorted(load - set(shape_exempt))
              if k in theirs and theirs[k].shape != own[k].shape] + list(problems)
    if missing or unexpected or shapes:
        raise ValueError(f"{where}: weights do not match the model (missing {missing[:5]}, unexpected "
                         f"{unexpected[:5]}, shape checkpoint vs model {shapes[:5]}); nothing was loaded")
    return load


def load_state_strictly(model: nn.Module, state: dict, where: str, ignore_prefix: str | None = None) -> None:
    """Load ``state`` only if every key and shape matches (frozen ``ignore_prefix`` weights aside,
    e.g. :data:`jopat_rl.modules.world_model.FROZEN_PREFIX`)."""
    kept = (lambda k: not k.startswith(ignore_prefix)) if ignore_prefix else None
    own = model.state_dict()
    load = check_state_matches(own, state, where, kept)
    check_state_values(own, {k: state[k] for k in load}, where)
    model.load_state_dict({k: state[k] for k in load}, strict=False)


def check_state_values(own: dict, theirs: dict, where: str) -> None:
    """Refuse saved weights that ``load_state_dict`` would silently cast or that poison every output:
    a floating weight stored as an integer or bool, or holding NaN/inf, named with what was found."""
    bad = []
    for k, v in theirs.items():
        want = own[k].dtype
        if want.is_floating_point and not (v.dtype.is_floating_point or v.dtype.is_complex):
            bad.append(f"{k}: stored as {v.dtype}, expected {want}")
        elif v.dtype.is_floating_point and v.numel() and not bool(torch.isfinite(v).all()):
            bad.append(f"{k}: {int((~torch.isfinite(v)).sum())} of {v.numel()} values are NaN or inf")
    if bad:
        raise ValueError(f"{where}: weights that cannot be this model's ({'; '.join(bad[:5])}"
                         f"{f'; and {len(bad) - 5} more' if len(bad) > 5 else ''}); nothing was loaded")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jopat_rl.checkpoint_io",
                                description="Rewrite a trusted pickled checkpoint as a weights-only one.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("convert", help="OLD -> NEW; UNPICKLES OLD (runs its code): only for files you trust")
    c.add_argument("old")
    c.add_argument("new")
    args = p.parse_args(argv)
    if os.path.abspath(args.old) == os.path.abspath(args.new):
        print("convert: NEW must be another file than OLD (OLD stays as it was)", file=sys.stderr)
        return 2
    convert(args.old, args.new)
    print(f"wrote {args.new}: loads with torch.load(weights_only=True)")
    return 0


__all__ = ["read_checkpoint", "UnsafeCheckpointError", "plain_data_problems", "check_plain_data", "convert",
           "config_mismatch", "check_config", "check_state_matches", "check_state_values", "load_state_strictly",
           "NON_ARCHITECTURAL_FIELDS"]


if __name__ == "__main__":
    sys.exit(main())

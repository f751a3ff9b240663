"""Read a TensorDict memmap folder that holds tensors only: nothing in it can run code.

``TensorDict.load_memmap`` unpickles non-tensor leaves (``other.pickle``) and imports the module
named by a tensorclass's ``_tensorclass_type``; a planted cache entry could run code through
either. The folders jopat-rl writes (the track cache's entries) hold plain tensors and nested
TensorDicts, so :func:`check_tensor_memmap` reads every ``meta.json`` (JSON, harmless) first and
refuses anything else: a non-tensor leaf, a tensorclass, a file that is neither ``meta.json`` nor a
listed leaf's ``.memmap``, or a leaf file shorter than its shape. Only then does
:func:`load_tensor_memmap` call tensordict (with ``allow_pickle=False`` as a second guard).

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> d = tempfile.mkdtemp() + "/entry"
    >>> _ = TensorDict({"windows": torch.zeros(2, 3), "n": torch.tensor(3)}, []).memmap(d)
    >>> load_tensor_memmap(d)["windows"].shape
    torch.Size([2, 3])
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from tensordict import TensorDict

__all__ = ["UnsafeMemmapError", "check_tensor_memmap", "load_tensor_memmap"]

_TENSORDICT_TYPE = str(TensorDict)
_DTYPES = {str(d): d for d in (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.uint8,
                               torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)}
_FOLDER_KEYS = {"shape", "device", "_type"}


class UnsafeMemmapError(ValueError):
    """A memmap folder holds something other than tensors (e.g. pickled data), or is malformed."""


def _meta(folder: Path, root: Path) -> dict:
    path = folder / "meta.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise UnsafeMemmapError(f"{root}: {path} is not readable JSON ({err}); nothing was loaded") from None
    if not isinstance(meta, dict) or meta.get("_type") != _TENSORDICT_TYPE or "_tensorclass_type" in meta:
        found = meta.get("_tensorclass_type") or meta.get("_type") if isinstance(meta, dict) else type(meta).__name__
        raise UnsafeMemmapError(f"{root}: {path} declares {found!r}; expected a plain {_TENSORDICT_TYPE} "
                                "(non-tensor data is pickled and could run code); nothing was loaded")
    return meta


def _check_leaf(folder: Path, key: str, leaf: dict, root: Path) -> None:
    dtype = _DTYPES.get(leaf.get("dtype"))
    shape = leaf.get("shape")
    if dtype is None or leaf.get("is_nested") or not (isinstance(shape, list)
                                                       and all(isinstance(s, int) and s >= 0 for s in shape)):
        raise UnsafeMemmapError(f"{root}: leaf {key!r} in {folder / 'meta.json'} is {leaf}; expected a dense tensor "
                                f"of one of {sorted(_DTYPES)}; nothing was loaded")
    path = folder / f"{key}.memmap"
    need = dtype.itemsize * int(torch.Size(shape).numel())
    found = path.stat().st_size if path.is_file() and not path.is_symlink() else None
    if need and (found is None or found < need):
        raise UnsafeMemmapError(f"{root}: {path} should hold {need} bytes ({dtype} {shape}); found "
                                f"{'no regular file' if found is None else f'{found} bytes'}; nothing was loaded")


def _check_folder(folder: Path, root: Path) -> None:
    meta = _meta(folder, root)
    allowed = {"meta.json"}
    for key, leaf in meta.items():
        if key in _FOLDER_KEYS:
            continue
        if not isinstance(leaf, dict):
            raise UnsafeMemmapError(f"{root}: entry {key!r} in {folder / 'meta.json'} is {leaf!r}; nothing was loaded")
        if leaf.get("type") == "TensorDict" and len(leaf) == 1:
            _check_folder(folder / key, root)
        elif "dtype" in leaf:
            _check_leaf(folder, key, leaf, root)
        else:
            raise UnsafeMemmapError(f"{root}: entry {key!r} in {folder / 'meta.json'} is {leaf} (a non-tensor "
                                    "field, stored pickled or as data); expected tensors only; nothing was loaded")
        allowed.add(key if leaf.get("type") == "TensorDict" else f"{key}.memmap")
    extra = sorted(set(os.listdir(folder)) - allowed)
    if extra:
        raise UnsafeMemmapError(f"{root}: {folder} holds {extra}, which its meta.json does not list as tensors "
                                "(e.g. other.pickle, pickled non-tensor data); nothing was loaded")


def check_tensor_memmap(path: str | os.PathLike) -> None:
    """Raise :class:`UnsafeMemmapError` unless the memmap folder ``path`` holds plain tensors only."""
    root = Path(path)
    _check_folder(root, root)


def load_tensor_memmap(path: str | os.PathLike) -> TensorDict:
    """``TensorDict.load_memmap(path)`` after :func:`check_tensor_memmap`; never unpickles."""
    check_tensor_memmap(path)
    return TensorDict.load_memmap(path, allow_pickle=False)

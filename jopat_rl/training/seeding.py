"""Seeding and the RNG states that a checkpoint must carry for an exact resume.

A JOPAT training step draws randomness from torch's global CPU generator (diffusion timesteps
and noise in :class:`~jopat_rl.objectives.JOPATLoss`, replay-buffer indices in torchrl's
``RandomSampler``), and possibly from ``random`` / ``numpy`` (data code) and CUDA. All four are
captured by :func:`get_rng_state` and restored by :func:`set_rng_state`.

The state is tensors and plain data only, so that a checkpoint loads with
``torch.load(weights_only=True)`` (:func:`jopat_rl.checkpoint_io.read_checkpoint`): python's and
numpy's Mersenne-Twister words as int64 tensors (numpy's own state holds an ``ndarray``, which
``weights_only`` refuses), torch's and CUDA's as the ByteTensors torch returns. The words are
copied exactly, so a restore is bit-identical. :func:`set_rng_state` also takes the tuple layout
that older checkpoints hold.

Example:
    >>> import random
    >>> s = get_rng_state()
    >>> a = random.random()
    >>> set_rng_state(s)
    >>> random.random() == a
    True
"""

from __future__ import annotations

import random

import numpy as np
import torch

__all__ = ["seed_everything", "get_rng_state", "set_rng_state", "plain_rng_state"]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _plain_python(state: tuple) -> dict:
    version, words, gauss_next = state
    # a host-side state saved as data: an explicit CPU device, whatever the default device is
    words = torch.tensor(words, dtype=torch.int64, device="cpu")
    return {"version": int(version), "words": words, "gauss_next": gauss_next}


def _plain_numpy(state: tuple) -> dict:
    name, keys, pos, has_gauss, cached = state
    return {"bit_generator": str(name), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def plain_rng_state(state: dict) -> dict:
    """``state`` in the tensor layout of :func:`get_rng_state` (an older tuple layout is converted)."""
    out = dict(state)
    if isinstance(state["python"], (tuple, list)):
        out["python"] = _plain_python(tuple(state["python"]))
    if isinstance(state["numpy"], (tuple, list)):
        out["numpy"] = _plain_numpy(tuple(state["numpy"]))
    return out


def get_rng_state() -> dict:
    state = {"python": _plain_python(random.getstate()), "numpy": _plain_numpy(np.random.get_state()),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    state = plain_rng_state(state)
    py, npy = state["python"], state["numpy"]
    random.setstate((py["version"], tuple(int(w) for w in py["words"].tolist()), py["gauss_next"]))
    np.random.set_state((npy["bit_generator"], npy["keys"].numpy().astype(np.uint32), npy["pos"],
                         npy["has_gauss"], npy["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])

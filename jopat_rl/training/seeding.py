"""Seeding and the RNG states that a checkpoint must carry for an exact resume.

A JOPAT training step draws randomness from torch's global CPU generator (diffusion timesteps
and noise in :class:`~jopat_rl.objectives.JOPATLoss`, replay-buffer indices in torchrl's
``RandomSampler``), and possibly from ``random`` / ``numpy`` (data code) and CUDA. All four are
captured by :func:`get_rng_state` and restored by :func:`set_rng_state`.
"""

from __future__ import annotations

import random

import numpy as np
import torch

__all__ = ["seed_everything", "get_rng_state", "set_rng_state"]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def get_rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])

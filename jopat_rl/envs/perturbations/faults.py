"""Simulator faults injected on purpose, to test that evaluation survives them
(:class:`jopat_rl.envs.fault_guard.FaultGuard`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jopat_rl.envs.perturbations.base import Perturbation, _mw

__all__ = ["SimFault", "SimFaultState", "InjectedSimFault"]


class InjectedSimFault(RuntimeError):
    """Raised by :class:`SimFault` ``kind="raise"`` (a stand-in for a simulator crash)."""


@dataclass
class SimFaultState:
    """One env's runtime state: the episode (reset count, 0-based) and the step within it."""

    episode: int = -1
    step: int = 0


@dataclass
class SimFault(Perturbation):
    """Break the simulation on purpose (to test fault handling): at step ``at_step`` of the
    episodes in ``episodes`` (reset counts, 0-based; ``None`` = every episode) either raise
    :class:`InjectedSimFault` (``kind="raise"``), write NaN into ``qpos`` (``kind="nan"``;
    MuJoCo then warns ``mjWARN_BADQPOS`` and resets the state), or kill the process with ``SIGSEGV``
    (``kind="segfault"``: a simulator crash no in-process guard survives, for the parallel evaluator's
    worker restart, :mod:`jopat_rl.evaluation.workers`)."""

    name: str = "fault"
    kind: str = "raise"
    at_step: int = 5
    episodes: tuple[int, ...] | None = None

    def __post_init__(self):
        if self.kind not in ("raise", "nan", "segfault"):
            raise ValueError(f"kind must be 'raise', 'nan' or 'segfault', got {self.kind!r}")

    def start(self, env) -> SimFaultState:
        return SimFaultState()

    def before_reset(self, env, rng, state: SimFaultState):
        state.episode += 1
        state.step = 0

    def before_step(self, env, rng, state: SimFaultState):
        state.step += 1
        if state.step != self.at_step or (self.episodes is not None and state.episode not in self.episodes):
            return
        if self.kind == "segfault":
            import os
            import signal

            os.kill(os.getpid(), signal.SIGSEGV)
        if self.kind == "raise":
            raise InjectedSimFault(f"injected simulator fault at step {state.step} of episode {state.episode}")
        _mw(env).data.qpos[:] = np.nan

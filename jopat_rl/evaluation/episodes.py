"""The episodes an evaluation runs: :class:`EpisodeSpec` and how a worker sets an episode up.

An episode is named by its spec alone (task, factory seed, episode index, step limit); its env seed
(:attr:`EpisodeSpec.env_seed`) and its policy-noise seed (:attr:`EpisodeSpec.noise_seed`) are hashed from
that identity, so its result does not depend on which worker runs it, in which order, or batched with which
other episodes. :func:`seed_episode` and :func:`libero_init_state` are the ``begin_episode`` hooks a worker
calls before each reset (module-level, so they pickle into the worker processes).

Example:
    >>> specs = episode_specs(["reach-v3"], seeds=[0], episodes=2, max_steps=150)
    >>> [s.key for s in specs]
    ['reach-v3|0|0', 'reach-v3|0|1']
    >>> specs[0].env_seed == EpisodeSpec("reach-v3", 0, 0, 10).env_seed  # the step limit is not part of it
    True
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Mapping, Sequence

__all__ = ["EpisodeSpec", "episode_specs", "libero_episode_specs", "seed_episode", "libero_init_state"]


def _hash_int(*parts) -> int:
    return int.from_bytes(hashlib.sha256("|".join(map(str, parts)).encode()).digest()[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run: ``task`` (``None`` for a single-task factory), the factory ``seed``, the ``episode``
    index within (task, seed) (LIBERO: the fixed init state id) and the evaluator's step limit."""

    task: str | None
    seed: int
    episode: int
    max_steps: int

    @property
    def key(self) -> str:
        """The episode's identity in the results log."""
        return f"{self.task}|{self.seed}|{self.episode}"

    @property
    def env_seed(self) -> int:
        """The env's seed for this episode (:func:`seed_episode`), from the episode's identity."""
        return _hash_int("env", self.task, self.seed, self.episode)

    @property
    def noise_seed(self) -> int:
        """The seed of this episode's policy-noise generator."""
        return _hash_int("policy", self.task, self.seed, self.episode)


def episode_specs(tasks: Sequence[str | None], seeds: Sequence[int], episodes: int, max_steps: int) -> list[EpisodeSpec]:
    """``episodes`` episodes per (task, seed), in task-major order."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    return [EpisodeSpec(t, int(s), i, int(max_steps)) for t in tasks for s in seeds for i in range(episodes)]


def libero_episode_specs(tasks: Sequence[str], init_states: int = 50, seed: int = 0,
                         max_steps: Mapping[str, int] | int | None = None) -> list[EpisodeSpec]:
    """The LIBERO protocol's episodes: for every ``"<suite>:<task_id>"`` task, one episode per fixed init state
    ``0 .. init_states-1``, at the suite's step limit (``LIBERO_MAX_STEPS``; an int overrides it), one fixed
    ``seed``."""
    from jopat_rl.envs.libero import LIBERO_MAX_STEPS

    specs = []
    for task in tasks:
        suite = task.rsplit(":", 1)[0]
        if isinstance(max_steps, int):
            limit = max_steps
        else:
            limits = dict(LIBERO_MAX_STEPS, **(max_steps or {}))
            if suite not in limits:
                raise KeyError(f"task {task!r}: no step limit for suite {suite!r}; known {sorted(limits)}")
            limit = limits[suite]
        specs += [EpisodeSpec(task, int(seed), i, int(limit)) for i in range(init_states)]
    return specs


def seed_episode(env, spec: EpisodeSpec) -> None:
    """Default episode set-up: ``env.set_seed(spec.env_seed)`` (Meta-World: the layout drawn at the reset)."""
    env.set_seed(spec.env_seed)


def libero_init_state(env, spec: EpisodeSpec) -> None:
    """LIBERO episode set-up: the next reset starts from fixed init state ``spec.episode`` (torchrl
    ``LiberoEnv`` ``init_state_mode="fixed"``), the env seeded from the episode's identity."""
    base = getattr(env, "base_env", env)
    if not hasattr(base, "init_states") or base.init_states is None:
        raise TypeError(f"libero_init_state: expected a LIBERO env with init_states, got {type(base).__name__}")
    if not 0 <= spec.episode < len(base.init_states):
        raise ValueError(f"episode {spec.episode}: the task has {len(base.init_states)} init states")
    base.init_state_mode = "fixed"
    base.init_state_id = int(spec.episode)
    env.set_seed(spec.env_seed)

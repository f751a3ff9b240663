"""Paired evaluation: exactly the first episode of one env per episode id, the envs stepped together.

:func:`first_episodes` runs ``env_factory(task=task, **{key: i})`` for every episode id ``i`` (an env
``seed`` by default, or e.g. a fixed ``layout``) in one torchrl ``SerialEnv`` and a single
``rollout``, and keeps each env's *first* episode. Every id therefore contributes one episode
whatever the policy does, on the layout that id selects, so two policies evaluated on the same ids
play the same episodes and their results pair episode by episode (the benchmark's paired
differences rely on it).

This is why it is not :func:`~jopat_rl.evaluation.evaluate` with ``num_envs > 1``: a collector
that asks for ``n`` complete trajectories keeps whichever finish first, so an env whose episodes
end early (often successes) contributes more of them, and which layouts are scored depends on the
policy. Batching the envs keeps the policy's batched inference (one chunk for all envs at each
replanning step); an env that is done is no longer stepped (torchrl partial steps) while the others
finish.

Example (state-only Meta-World with the scripted expert, about 3 s):
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
    'egl'
    >>> from functools import partial
    >>> from jopat_rl.envs.metaworld import make_metaworld_env
    >>> from jopat_rl.experts import make_metaworld_expert
    >>> eps = first_episodes(make_metaworld_expert("reach-v3"), partial(make_metaworld_env, pixels=False),
    ...                      "reach-v3", seeds=[100, 101, 102], max_steps=100)
    >>> [e.episode for e in eps], all(e.success for e in eps)
    ([100, 101, 102], True)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import partial
from typing import Callable, Sequence

import torch
from torchrl.envs import EnvBase, SerialEnv

from jopat_rl.keys import SUCCESS

__all__ = ["EpisodeOutcome", "first_episodes"]


@dataclass(frozen=True)
class EpisodeOutcome:
    """One evaluated episode: its id (the env's seed or layout), whether it succeeded, its length in steps."""

    episode: int
    success: bool
    length: int

    def as_dict(self) -> dict:
        return asdict(self)


def _first_episode(success: torch.Tensor, done: torch.Tensor) -> tuple[bool, int]:
    """Success and length of the first episode in one env's ``[T]`` success / done flags."""
    ends = done.nonzero()
    length = int(ends[0]) + 1 if len(ends) else int(done.shape[0])
    return bool(success[:length].any()), length


def first_episodes(policy, env_factory: Callable[..., EnvBase], task: str | None, seeds: Sequence[int],
                   max_steps: int, success_key=("next", SUCCESS), key: str = "seed") -> list[EpisodeOutcome]:
    """The first episode of ``env_factory(task=task, **{key: i})`` for each id ``i`` in ``seeds`` (module doc).

    Args:
        policy: a TensorDict policy for the batched env (e.g. :func:`~jopat_rl.modules.make_jopat_policy`,
            a scripted expert); it is called on all envs at once.
        env_factory: ``env_factory(task=..., seed=...)`` (``task`` omitted when None) returning an env
            whose steps carry ``success_key``.
        max_steps: the rollout's length; an episode still running then is a failure of that length.
        key: the factory's keyword the ids go to: ``"seed"``, or ``"layout"`` for a factory whose envs
            share one seed (Meta-World: one ``MT1`` of 50 layouts, built once per process).
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("first_episodes: seeds is empty")
    kwargs = {} if task is None else {"task": task}
    env = SerialEnv(len(seeds), [partial(env_factory, **{key: s}, **kwargs) for s in seeds])
    try:
        with torch.no_grad():
            td = env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True)
    finally:
        env.close()
    if success_key not in td.keys(True):
        raise KeyError(f"the env must output {success_key!r}; the rollout has {list(td.keys(True, True))[:8]}")
    n, steps = len(seeds), td.batch_size[-1]
    success = td.get(success_key).reshape(n, steps, -1).any(-1)
    done = td.get(("next", "done")).reshape(n, steps, -1).any(-1)
    return [EpisodeOutcome(s, *_first_episode(success[i], done[i])) for i, s in enumerate(seeds)]

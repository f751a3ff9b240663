"""The episode-source interface every JOPAT data source follows.

A source is a sequence of episodes addressed by a stable integer ``episode_id`` (used for sharding and
cache names). :class:`EpisodeSource` says what the data builder (:func:`~jopat_rl.data.builder.make_train_data`),
the track cache and the window sampler read from one, the same way for the Meta-World expert, a video
folder, a LeRobot dataset, LIBERO demo files and in-memory episodes:

* ``episode_ids()``, ``len(source)``, ``load(episode_id)`` -> :class:`~jopat_rl.data.episode.Episode`;
* ``default_tracker()``: the tracker its tracks come from (Lucas-Kanade unless the source knows better);
* ``num_frames(episode_id)``: frames the episode adds to the frame store (without decoding, where it can);
* ``tasks`` (distinct task strings, in the source's own order; ``[]`` when it names none),
  ``episode_task(episode_id)`` and ``task_index_map(task_names)``;
* ``action_dim`` (``None``: no actions), ``state_dim`` (0: no proprioception), ``camera_keys``;
* ``close()``: release simulators and renderers (the loaded episodes stay valid).

Why a base class and not only a ``typing.Protocol``: most sources lack tasks, states or a cheap frame
count, and the defaults here give them one meaning (no tasks, no state, count by loading) instead of
``getattr(source, ..., None)`` guesses at every caller.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from jopat_rl.data.sources import EpisodeListSource
    >>> src = EpisodeListSource([TensorDict({"pixels": torch.zeros(5, 3, 4, 4, dtype=torch.uint8)}, [5])])
    >>> isinstance(src, EpisodeSource), src.tasks, src.action_dim, src.state_dim, src.num_frames(0)
    (True, [], None, 0, 5)
"""
from __future__ import annotations

import abc
from typing import Sequence

__all__ = ["EpisodeSource"]


class EpisodeSource(abc.ABC):
    """A sequence of episodes with the metadata the data builder reads (see the module docstring)."""

    #: how error messages name this source (e.g. ``"the LeRobot dataset lerobot/pusht"``)
    description = "the source"
    #: the cameras the episodes' frames come from, the tracked one first (empty: one unnamed camera)
    camera_keys: Sequence[str] = ()

    @abc.abstractmethod
    def episode_ids(self) -> list[int]:
        """The ids of the episodes this source serves, in order."""

    @abc.abstractmethod
    def load(self, episode_id: int):
        """The :class:`~jopat_rl.data.episode.Episode` ``episode_id``."""

    def __len__(self) -> int:
        return len(self.episode_ids())

    def default_tracker(self):
        """The tracker this source's tracks come from: Lucas-Kanade for ordinary frames."""
        from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

        return LucasKanadeTracker()

    def num_frames(self, episode_id: int) -> int:
        """The episode's frame count (here by loading it; sources that can read it from metadata do)."""
        return int(self.load(episode_id).data.batch_size[0])

    @property
    def tasks(self) -> list[str]:
        """The distinct task strings of the source, in its own order; ``[]`` when it names none."""
        return []

    def episode_task(self, episode_id: int) -> str | None:
        """The task string of an episode (``None`` when the source names no tasks)."""
        return None

    def task_index_map(self, task_names: Sequence[str]) -> dict[int, int]:
        """``{episode_id: index of its task in task_names}``; a task missing from ``task_names`` (a model's
        ``JOPATConfig.task_names``) is an error listing the source's tasks."""
        index = {name: i for i, name in enumerate(task_names)}
        by_episode = {e: self.episode_task(e) for e in self.episode_ids()}
        unknown = sorted(set(by_episode.values()) - set(index), key=str)
        if unknown:
            raise ValueError(f"model.task_names {list(task_names)} lacks the tasks {unknown} of {self.description}; "
                             f"its tasks are {self.tasks}")
        return {e: index[t] for e, t in by_episode.items()}

    @property
    def action_dim(self) -> int | None:
        """The width of the episodes' ``action`` (``None``: the source holds no actions)."""
        return None

    @property
    def state_dim(self) -> int:
        """The width of the episodes' ``state`` (0: no proprioception)."""
        return 0

    def close(self) -> None:
        """Release simulators and renderers; nothing to release by default."""
        return None

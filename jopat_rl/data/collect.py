"""Scripted-expert demonstrations written to a LeRobot v3 dataset, resumably.

:func:`collect_trajectory` is the collection core: one complete trajectory of ``policy`` in
``env`` after ``env.set_seed(seed)``, through a TorchRL :class:`~torchrl.collectors.Collector`
(``trajs_per_batch=1``, ``traj_format="cat"``). A policy (sub)module with a ``set_seed(seed)``
method, such as the noisy Meta-World expert (:func:`jopat_rl.experts.make_metaworld_expert`),
is re-seeded with the same seed, so the trajectory is reproducible from ``seed``, noise included.
It serves :func:`collect_demos` and the in-memory
:class:`~jopat_rl.data.sources.MetaWorldExpertSource`.

:func:`collect_demos` runs ``policy`` on ``env_factory()`` with :func:`collect_trajectory`
(one complete trajectory per attempt), and writes
each kept episode with ``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` /
``finalize``. Features are derived from the env's specs:

======================================  =========================================
TensorDict key                          LeRobot feature
======================================  =========================================
``"pixels"`` uint8 ``[3, H, W]``        ``observation.images.<camera_name>``
``"state"``                             ``observation.state``
other float observations, e.g.          ``observation.<key with dots>``, e.g.
``("sim", "body_xpos")``                ``observation.sim.body_xpos`` (float64 entries,
                                        e.g. ``("sim", "physics_state")``, stay float64)
``"action"``                            ``action``
``("next", "reward"/"done"/"success")`` ``next.reward`` / ``next.done`` / ``next.success``
(collection attempt seed)               ``episode_seed`` (int64)
======================================  =========================================

Attempt ``k`` resets the env after ``env.set_seed(seed + k)``, so every episode is
reproducible from its ``episode_seed``. Only successful episodes are kept unless
``successful_only=False``. The dataset is finalized after every ``checkpoint_every``
saved episodes (and on any exception), so an interrupted run leaves a valid dataset;
calling :func:`collect_demos` again with the same ``root`` reopens it and continues
with the next unused seed until ``num_episodes`` episodes are stored: no episode is
written twice.

Example:
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")  # doctest: +SKIP
    >>> from functools import partial
    >>> from jopat_rl.envs.metaworld import make_metaworld_env
    >>> from jopat_rl.experts import make_metaworld_expert
    >>> summary = collect_demos(partial(make_metaworld_env, "reach-v3", image_size=64),
    ...                         make_metaworld_expert("reach-v3"), root="/tmp/demos/reach",
    ...                         num_episodes=2, task_description="reach the goal", fps=80)  # doctest: +SKIP
    >>> from lerobot.datasets.lerobot_dataset import LeRobotDataset
    >>> LeRobotDataset("local/reach", root="/tmp/demos/reach").num_episodes  # doctest: +SKIP
    2
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Composite
from torchrl.envs import EnvBase

from jopat_rl.atomic import atomic_write_text
from jopat_rl.keys import ACTION, PIXELS, PIXELS_HISTORY, STATE, SUCCESS

__all__ = ["collect_demos", "collect_trajectory", "CollectSummary", "features_from_env", "SEED_FEATURE"]

SEED_FEATURE = "episode_seed"
_SIDECAR = "meta/jopat_collect.json"
_SKIP_OBS = {PIXELS_HISTORY, "is_init", "step_count", "done", "terminated", "truncated", SUCCESS}
_NP_DTYPES = {torch.float32: "float32", torch.float64: "float64", torch.float16: "float32",
              torch.int64: "int64", torch.int32: "int64", torch.bool: "bool"}


@dataclass
class CollectSummary:
    """What one :func:`collect_demos` call did."""

    root: Path
    repo_id: str
    total_episodes: int
    saved: int = 0
    attempts: int = 0
    failed: int = 0
    seeds_saved: list[int] = field(default_factory=list)

    def record_saved(self, seed: int) -> None:
        """Count one saved episode (collected with ``seed``)."""
        self.saved += 1
        self.total_episodes += 1
        self.seeds_saved.append(seed)


def _key_name(key) -> str:
    return ".".join(key) if isinstance(key, tuple) else str(key)


def features_from_env(env: EnvBase, camera_name: str = "main", keep_sim_state: bool = True
                      ) -> tuple[dict, dict]:
    """LeRobot ``features`` for ``env`` and the ``{feature: tensordict key}`` map used to fill them."""
    features: dict[str, dict] = {}
    source: dict[str, object] = {}
    obs_spec: Composite = env.observation_spec
    for key in obs_spec.keys(True, True):
        spec = obs_spec[key]
        top = key[0] if isinstance(key, tuple) else key
        if top in _SKIP_OBS or (not keep_sim_state and top == "sim"):
            continue
        if key == PIXELS:
            c, h, w = spec.shape[-3:]
            if spec.dtype != torch.uint8 or c != 3:
                raise ValueError(f"key {PIXELS!r}: expected uint8 [3, H, W], got {spec.dtype} {tuple(spec.shape)}")
            name = f"observation.images.{camera_name}"
            features[name] = {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        else:
            if spec.dtype not in _NP_DTYPES:
                continue
            name = "observation.state" if key == STATE else f"observation.{_key_name(key)}"
            shape = tuple(spec.shape) or (1,)
            features[name] = {"dtype": _NP_DTYPES[spec.dtype], "shape": shape, "names": None}
        source[name] = key
    act = env.full_action_spec[ACTION]
    features["action"] = {"dtype": "float32", "shape": tuple(act.shape), "names": None}
    source["action"] = ACTION
    for k, dtype in (("reward", "float32"), ("done", "bool"), (SUCCESS, "bool")):
        if k == "reward" and "reward" not in env.full_reward_spec.keys():
            continue
        features[f"next.{k}"] = {"dtype": dtype, "shape": (1,), "names": None}
        source[f"next.{k}"] = ("next", k)
    features[SEED_FEATURE] = {"dtype": "int64", "shape": (1,), "names": None}
    return features, source


def _to_numpy(name: str, value: torch.Tensor, feature: dict) -> np.ndarray:
    arr = value.detach().cpu()
    if feature["dtype"] == "image":
        return arr.permute(1, 2, 0).contiguous().numpy()
    arr = arr.numpy().astype(feature["dtype"])
    return arr.reshape(feature["shape"])


def _read_sidecar(root: Path) -> dict:
    path = root / _SIDECAR
    return json.loads(path.read_text()) if path.exists() else {}


def _write_sidecar(root: Path, data: dict) -> None:
    atomic_write_text(root / _SIDECAR, json.dumps(data, indent=1))


def _open_existing(repo_id: str, root: Path, features: dict):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    have = {k: v for k, v in ds.features.items() if k not in
            ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    if set(have) != set(features):
        raise ValueError(
            f"dataset at {root} has features {sorted(have)}, but this env produces {sorted(features)}; "
            "use another root to collect a different layout"
        )
    seeds: list[int] = []
    if ds.num_episodes:
        col = ds.hf_dataset.with_format(None)[SEED_FEATURE]
        eps = ds.hf_dataset.with_format(None)["episode_index"]
        first = {}
        for s, e in zip(col, eps):
            first.setdefault(int(e), int(np.asarray(s).reshape(-1)[0]))
        seeds = [first[e] for e in sorted(first)]
    return ds, seeds


def _seed_policy(policy, seed: int) -> None:
    modules = policy.modules() if isinstance(policy, nn.Module) else [policy]
    for m in modules:
        fn = getattr(m, "set_seed", None)
        if callable(fn):
            fn(seed)


def collect_trajectory(env: EnvBase, policy, seed: int, *, frames_per_batch: int = 100) -> TensorDictBase:
    """One complete trajectory ``[T]`` of ``policy`` in the unbatched ``env`` (see the module docstring).

    ``env.set_seed(seed)`` (and ``set_seed`` on the policy's modules that have one) comes first; the
    collector then resets the env and steps it until the episode is done. ``traj["pixels"][t]`` is the
    observation ``traj["action"][t]`` was taken at. The env is left open and unchanged (the collector
    appends no transforms to it: policies that need some must come with an env that has them).
    """
    env.set_seed(seed)
    _seed_policy(policy, seed)
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1,
                          trajs_per_batch=1, traj_format="cat", auto_register_policy_transforms=False)
    try:
        return next(iter(collector))
    finally:
        collector.shutdown(close_env=False)


def collect_demos(
    env_factory: Callable[[], EnvBase],
    policy,
    root: str | Path,
    num_episodes: int,
    *,
    repo_id: str | None = None,
    task_description: str = "",
    fps: int = 10,
    seed: int = 0,
    successful_only: bool = True,
    keep_sim_state: bool = False,
    camera_name: str = "main",
    max_attempts: int | None = None,
    checkpoint_every: int = 1,
    use_videos: bool = False,
    robot_type: str | None = None,
    progress: bool = True,
    frames_per_batch: int = 100,
) -> CollectSummary:
    """Collect until ``root`` holds ``num_episodes`` episodes (see the module docstring).

    Args:
        env_factory: ``env_factory()`` returns one unbatched env (it is built once).
        policy: TensorDict policy, e.g. :func:`jopat_rl.experts.make_metaworld_expert`.
        root: local dataset folder; an existing dataset there is resumed.
        num_episodes: total episodes wanted in the dataset (not per call).
        repo_id: LeRobot ``repo_id`` (default ``"local/<root name>"``); only a name, nothing is uploaded.
        task_description: LeRobot ``task`` string for every frame.
        fps: frame rate recorded in the dataset metadata.
        seed: attempt ``k`` uses ``seed + k``.
        successful_only: drop episodes without any ``("next", "success")``.
        keep_sim_state: keep the env's ``"sim"`` entries (body poses, camera
            intrinsics/extrinsics, the physics state the ground-truth tracker replays),
            i.e. make the env with ``sim_state=True``.
        max_attempts: stop after this many attempts in this call (default ``3 * missing + 10``).
        checkpoint_every: finalize (close the parquet writers) every this many saved episodes.
        use_videos: store frames as mp4 (compact; reading back needs FFmpeg shared
            libraries for torchcodec) instead of PNG images inside the parquet files.
        progress: show a tqdm progress bar.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    root = Path(root)
    repo_id = repo_id or f"local/{root.name}"
    env = _checked_env(env_factory(), keep_sim_state)
    features, source = features_from_env(env, camera_name=camera_name, keep_sim_state=keep_sim_state)
    dataset, seeds_done, next_attempt = _open_dataset(repo_id, root, features, fps=fps, robot_type=robot_type,
                                                      use_videos=use_videos, seed=seed)
    summary = CollectSummary(root=root, repo_id=repo_id, total_episodes=len(seeds_done))
    missing = num_episodes - len(seeds_done)
    max_attempts = 3 * max(missing, 0) + 10 if max_attempts is None else max_attempts
    bar = tqdm(total=num_episodes, initial=len(seeds_done), desc=f"demos {repo_id}", disable=not progress)
    since_checkpoint = 0
    try:
        while summary.total_episodes < num_episodes and summary.attempts < max_attempts:
            ep_seed = seed + next_attempt
            traj = collect_trajectory(env, policy, ep_seed, frames_per_batch=frames_per_batch)
            summary.attempts += 1
            next_attempt += 1
            if bool(traj.get(("next", SUCCESS)).any()) or not successful_only:
                _write_episode(dataset, traj, features, source, task_description, ep_seed)
                summary.record_saved(ep_seed)
                since_checkpoint += 1
                bar.update(1)
            else:
                summary.failed += 1
            _write_sidecar(root, {"next_attempt": next_attempt, "seed": seed, "repo_id": repo_id})
            bar.set_postfix(attempts=summary.attempts, failed=summary.failed)
            if since_checkpoint >= checkpoint_every and summary.total_episodes < num_episodes:
                dataset.finalize()
                dataset = LeRobotDataset(repo_id, root=root)
                since_checkpoint = 0
    finally:
        bar.close()
        dataset.finalize()
        env.close()
    return summary


def _checked_env(env: EnvBase, keep_sim_state: bool) -> EnvBase:
    if env.batch_size != torch.Size([]):
        raise ValueError(f"collect_demos needs an unbatched env, got batch_size={tuple(env.batch_size)}")
    if keep_sim_state and "sim" not in env.observation_spec.keys():
        raise ValueError("keep_sim_state=True but the env has no 'sim' observations; build it with sim_state=True")
    return env


def _open_dataset(repo_id: str, root: Path, features: dict, *, fps: int, robot_type, use_videos: bool, seed: int):
    """``(dataset, seeds already saved, next attempt)``: the dataset at ``root`` resumed, or a new one."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if (root / "meta" / "info.json").exists():
        dataset, seeds_done = _open_existing(repo_id, root, features)
    else:
        dataset = LeRobotDataset.create(repo_id, fps=fps, features=features, root=root,
                                        robot_type=robot_type, use_videos=use_videos)
        seeds_done = []
    next_attempt = int(_read_sidecar(root).get("next_attempt", 0))
    if seeds_done:
        next_attempt = max(next_attempt, max(seeds_done) - seed + 1)
    return dataset, seeds_done, next_attempt


def _write_episode(dataset, traj: TensorDictBase, features: dict, source: dict, task: str, ep_seed: int) -> None:
    n = traj.shape[0]
    for t in range(n):
        step = traj[t]
        frame = {"task": task}
        for name, key in source.items():
            frame[name] = _to_numpy(name, step.get(key), features[name])
        frame[SEED_FEATURE] = np.array([ep_seed], dtype=np.int64)
        dataset.add_frame(frame)
    dataset.save_episode()

"""``make_*`` builders shared by the recipes (``recipes/*/utils.py`` call these).

The data builders turn a recipe's ``data.*`` settings into :class:`~jopat_rl.data.builder.DataPart` s and
hand them to :func:`~jopat_rl.data.builder.make_train_data`, which returns the
:class:`~jopat_rl.data.builder.TrainData` (buffers, statistics, action and state widths, task names).

Meta-World data without any download: scripted-expert episodes collected through
:class:`~jopat_rl.envs.metaworld.MetaWorldEnv` and a torchrl ``Collector``
(:class:`~jopat_rl.data.sources.MetaWorldExpertSource`, at the model's resolution), simulator
ground-truth point tracks cached on disk, and torchrl replay buffers over one frame store:

* demonstrations of the target task (actions kept);
* action-free videos of *other* tasks (``action_free=True``: actions dropped, so the samples
  carry ``is_action_free=True`` and the loss masks the action branch).

Camera convention: one for training, evaluation and reports. The training frames are
``MetaWorldEnv``'s own frames (its defaults: ``corner*`` cameras upright) and their ground-truth
tracks live in that image; :func:`make_eval_env_factory` builds the same env with the same
defaults, so a policy sees at evaluation the frames it was trained on.
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import torch
from tensordict import TensorDict

from jopat_rl import JOPATConfig
from jopat_rl import keys as K
from jopat_rl.data.builder import DataPart, TrainData, make_train_data, task_names_for
from jopat_rl.data.sources import MemoSource

if TYPE_CHECKING:
    from jopat_rl.data.windows import WindowSpec

__all__ = ["make_metaworld_source", "make_metaworld_data", "make_folder_data", "make_synthetic_data", "make_model",
           "make_eval_env_factory", "make_policy", "make_synthetic_sampler", "evaluate_baselines", "held_out_windows"]


def make_metaworld_source(task: str, num_episodes: int, steps: int, camera: str, image_size: int, seed: int,
                          noise: float = 0.0) -> MemoSource:
    """Scripted-expert episodes of ``MetaWorldEnv`` (its default, upright camera convention), memoised."""
    from jopat_rl.data.sources import MetaWorldExpertSource

    return MemoSource(MetaWorldExpertSource(task, num_episodes, steps, camera=camera, size=(image_size, image_size),
                                            seed=seed, noise=noise))


# v2: tracks in MetaWorldEnv's (upright) image; v1 caches hold tracks in the raw, upside-down corner image
_CACHE_VERSION = "v2"


def _cache_dir(root: Path, task: str, n: int, steps: int, camera: str, size: int, grid: int, seed: int,
               noise: float, spec: WindowSpec) -> Path:
    # the readable part names the data; the digest covers the whole window spec (extract_tracks checks the
    # full key, tracker included, inside: a mismatch is rebuilt, never reused)
    from dataclasses import asdict

    from jopat_rl.data.track_cache import key_digest

    return root / (f"{task}_n{n}_T{steps}_{camera}_{size}px_g{grid}_Hp{spec.track_horizon}_seed{seed}"
                   f"_noise{noise:g}_{_CACHE_VERSION}_w{key_digest(asdict(spec), 8)}")


def make_metaworld_data(*, task: str | Sequence[str] | None, num_demos: int, video_tasks: Sequence[str],
                        videos_per_task: int, steps: int, camera: str, image_size: int, grid_size: int,
                        work_dir: str | os.PathLike, batch_size: int, spec: WindowSpec, seed: int = 0,
                        noise: float = 0.0, progress: bool = True,
                        task_names: Sequence[str] | None = None) -> TrainData:
    """Collect, track (ground truth) and buffer ``num_demos`` demonstrations of each task in ``task``
    (one name or several, for a multi-task model) and action-free videos of ``video_tasks``, cut into
    the windows of ``spec`` (``WindowSpec.from_config(model_cfg)``). With ``task_names`` (the model's
    ``JOPATConfig.task_names``) every sample carries the ``task_index`` of its task, demo or video.
    Track caches under ``work_dir/tracks`` are reused by later runs."""
    work_dir = Path(work_dir)
    demo_tasks = [task] if isinstance(task, str) else list(task or [])
    groups = [("demo", t, num_demos, False) for t in demo_tasks if num_demos > 0]
    groups += [("video", t, videos_per_task, True) for t in video_tasks if videos_per_task > 0]
    names = task_names_for([g[1] for g in groups], task_names, infer=False)  # Meta-World: the model's names only
    unknown = [] if names is None else sorted({g[1] for g in groups} - set(names))
    if unknown:
        raise ValueError(f"model.task_names {list(task_names)} lacks the data's tasks {unknown}")
    index = {name: i for i, name in enumerate(names or [])}

    def successes(src) -> dict:
        return {"expert_successes": sum(bool(e.info.get("success")) for e in src.episodes.values())}

    parts = [DataPart(partial(make_metaworld_source, t, n, steps, camera, image_size, seed, noise),
                      _cache_dir(work_dir / "tracks", t, n, steps, camera, image_size, grid_size, seed, noise, spec),
                      action_free=action_free, task_index=None if names is None else index[t],
                      num_frames=n * steps, stats="episodes", label={"kind": kind, "task": t}, describe=successes)
             for kind, t, n, action_free in groups]
    data = make_train_data(parts, spec, grid_size=grid_size, work_dir=work_dir, batch_size=batch_size,
                           task_names=names, progress=progress)
    data.info = {"demo_task": task if isinstance(task, str) else demo_tasks, "video_tasks": list(video_tasks),
                 **data.info}
    return data


def make_model(model_cfg: JOPATConfig, init_from: str | os.PathLike | None = None, use_ema: bool = True,
               demo_actions: torch.Tensor | None = None, seed: int = 0, action_dim_from: str = "model.action_dim",
               device: torch.device | str = "cpu", demo_states: torch.Tensor | None = None, init_from_reinit=()):
    """A world model on ``device``, optionally initialised from a checkpoint, with the action normaliser
    fitted on ``demo_actions`` (the normaliser is a buffer, so it travels with every checkpoint) and,
    for ``state_dim > 0``, the state normaliser on ``demo_states``.

    The weights are made (and loaded) on the CPU, so a seed gives the same initial model on every device,
    then moved; the EMA copy and the optimizer state that ``train()`` makes follow the model there.

    A checkpoint whose ``action_dim`` differs from ``model_cfg.action_dim`` is refused, naming both, unless
    ``init_from_reinit`` holds ``"action"``; ``action_dim_from`` says where this run's value came from (the data,
    or the user's ``model.action_dim``). Everything else loads strictly
    (:func:`~jopat_rl.training.checkpoint.init_from_checkpoint`: ``init_from_reinit`` groups keep their fresh
    initialisation, and a checkpoint without task conditioning gets a fresh task embedding); what was
    re-initialised or added is printed."""
    from jopat_rl.modules import JOPATWorldModel
    from jopat_rl.training.checkpoint import ActionDimMismatch, init_from_checkpoint
    from recipes.common.recipe_config import RecipeConfigError

    torch.manual_seed(seed)
    model = JOPATWorldModel(model_cfg)
    if init_from:
        try:
            report = init_from_checkpoint(model, init_from, reinit=list(init_from_reinit), use_ema=use_ema)
        except ActionDimMismatch as err:
            raise RecipeConfigError(
                f"model.action_dim: the checkpoint init_from={init_from} has action_dim={err.checkpoint}, but "
                f"{action_dim_from} gives {err.model}: finetune on data with {err.checkpoint}-d "
                f"actions, pretrain again with model.action_dim={err.model}, or set "
                f"init_from_reinit=[action] to re-initialise the action layers (another robot's actions)") from err
        except ValueError as err:  # another architecture (num_views, hidden_dim, ...): a config error, not a crash
            if "written for another model config" not in str(err):
                raise
            raise RecipeConfigError(f"init_from: {err}; set the model.* fields it names to the checkpoint's "
                                    f"(e.g. +model.num_views) or start from a checkpoint of this model") from None
        print("\n".join(report.lines()))
    if demo_actions is not None:
        model.action_norm.fit(demo_actions)
    if demo_states is not None and model_cfg.state_dim > 0:  # proprioception, normalised like the actions
        model.state_norm.fit(demo_states)
    return model.to(device)


def make_eval_env_factory(model_cfg: JOPATConfig, camera: str | Sequence[str], max_steps: int, pixels: bool = True,
                          layout_seed: int | None = None):
    """``factory(task=..., seed=...)`` for :func:`~jopat_rl.evaluation.evaluate`: ``MetaWorldEnv`` with its
    defaults (the training frames' camera convention) at the model's resolution, with the policy transforms
    (and, for a task-conditioned model, the task's ``task_index``). With ``layout_seed`` the factory is
    called as ``factory(task=..., layout=i)``: layout ``i`` of ``MT1(task, seed=layout_seed)``. ``camera`` may list
    one camera per model view (``model_cfg.num_views``, e.g. ``["corner", "gripperPOV"]``); a count that differs
    from the model's views is refused by the policy transforms' view check before any episode."""
    from torchrl.envs import TransformedEnv

    from jopat_rl.envs.metaworld import MetaWorldEnv
    from jopat_rl.transforms import make_policy_transforms

    def factory(task: str, seed: int | None = None, layout: int | None = None):
        seed = layout_seed if seed is None else seed
        if not pixels:
            return MetaWorldEnv(task, seed=seed, max_steps=max_steps, pixels=False, layout=layout)
        cameras = [camera] if isinstance(camera, str) else list(camera)
        env = MetaWorldEnv(task, seed=seed, cameras=cameras, image_size=model_cfg.image_size, max_steps=max_steps,
                           layout=layout)
        return TransformedEnv(env, make_policy_transforms(model_cfg, task=task))

    return factory


def make_policy(model, seed: int = 0, return_predictions: bool = False, precision: str | None = None):
    """The receding-horizon policy of ``model`` (eval mode), sampling with a generator seeded ``seed`` on
    the model's device; observations go to the model's device, actions come back on the env's."""
    from jopat_rl.modules import make_jopat_policy

    return make_jopat_policy(model.eval(), return_predictions=return_predictions, seed=seed, precision=precision)


def evaluate_baselines(task: str, seeds: Sequence[int], episodes: int, max_steps: int,
                       random_episodes: int | None = None, specs=None, num_workers: int = 1):
    """The scripted expert and a uniform-random policy on the same held-out seeds (state-only env).

    With ``specs`` (the :class:`~jopat_rl.evaluation.EpisodeSpec` list a policy was evaluated on by
    :func:`~jopat_rl.evaluation.evaluate`), the expert plays exactly those episodes of
    ``task``, so that it pairs with that policy episode by episode. The random policy always runs through
    :func:`~jopat_rl.evaluation.evaluate` (its actions come from the global generator, not per episode)."""
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.evaluation import evaluate
    from jopat_rl.experts import make_metaworld_expert

    factory = partial(make_metaworld_env, pixels=False, max_steps=max_steps)
    if specs is not None:
        mine = [s for s in specs if s.task == task]
        expert = evaluate({task: make_metaworld_expert(task)}, factory, mine, num_workers=num_workers,
                          progress=False)
    else:
        expert = evaluate({task: make_metaworld_expert(task)}, factory, episodes=episodes, seeds=seeds,
                          frames_per_batch=max_steps)
    rnd = evaluate("random", factory, episodes=random_episodes or episodes, seeds=seeds, tasks=[task],
                   frames_per_batch=max_steps)
    return expert[task], rnd[task]


def held_out_windows(task: str, camera: str, image_size: int, grid_size: int, steps: int, seeds: Sequence[int],
                     work_dir: str | os.PathLike, *, spec: WindowSpec, every: int = 1) -> TensorDict:
    """Windows of ``spec`` (with ground-truth tracks and visibility) of one held-out expert episode per
    seed in ``seeds``: anchors ``0, every, 2 every, ...`` of each, concatenated, with their anchor
    ``step`` and ``seed``. The tracks are cached under ``work_dir/tracks`` like the training data's."""
    from jopat_rl.data.track_cache import TrackCache, extract_tracks
    from jopat_rl.data.windows import build_window_samples

    if every < 1:
        raise ValueError(f"held_out_windows: every={every} must be >= 1")
    parts = []
    for seed in seeds:
        src = make_metaworld_source(task, 1, steps, camera, image_size, int(seed))
        cache = _cache_dir(Path(work_dir) / "tracks", task, 1, steps, camera, image_size, grid_size, int(seed), 0.0,
                           spec)
        extract_tracks(src, cache, spec=spec, grid_size=grid_size, progress=False)
        ep = src.load(0)
        src.close()
        samples = build_window_samples(ep.data, TrackCache(cache).read(0)["windows"], spec,
                                       action_dim=ep.data[K.ACTION].shape[-1])
        samples = samples[samples["step"] % every == 0]
        samples["seed"] = torch.full(samples.batch_size, int(seed))
        parts.append(samples)
    return torch.cat(parts)


def make_synthetic_sampler(model_cfg: JOPATConfig, num_samples: int, batch_size: int, seed: int = 0,
                           action_free: bool = False):
    """``sample(batch_size=batch_size)`` over a fixed synthetic dataset of ``model_cfg``'s windows
    (:func:`~jopat_rl.data.synthetic.make_synthetic_batch`); indices come from torch's global RNG, so
    they are part of the checkpointed RNG state."""
    from jopat_rl.data.synthetic import make_synthetic_batch

    data = make_synthetic_batch(model_cfg, num_samples, seed=seed,
                                action_free=torch.full((num_samples,), action_free) if action_free else None)
    default = batch_size

    def sample(batch_size: int | None = None):
        return data[torch.randint(0, num_samples, (batch_size or default,))]

    sample.data = data
    return sample


def make_synthetic_data(model_cfg: JOPATConfig, num_samples: int, batch_size: int, seed: int = 0) -> TrainData:
    """Synthetic demonstrations and their action-free twins (smoke tests, resume and DDP checks), made with
    ``model_cfg``'s windows and ``action_dim`` (synthetic data has no action size of its own)."""
    demo = make_synthetic_sampler(model_cfg, num_samples, batch_size, seed=seed)
    video = make_synthetic_sampler(model_cfg, num_samples, batch_size, seed=seed + 1, action_free=True)

    class _RB:  # the two attributes TrainData.sampler uses
        def __init__(self, fn):
            self.sample, self.batch_size = fn, batch_size

    return TrainData(_RB(demo), _RB(video), demo.data["action_chunk"].reshape(-1, model_cfg.action_dim), None,
                     {"kind": "synthetic", "demo_windows": num_samples, "video_windows": num_samples, "frames": 0,
                      "action_dim": model_cfg.action_dim}, action_dim=model_cfg.action_dim,
                     state_dim=model_cfg.state_dim)


def _check_num_views(model_cfg: JOPATConfig, cams) -> None:
    from recipes.common.recipe_config import RecipeConfigError

    if model_cfg.num_views != len(cams):
        raise RecipeConfigError(f"model.num_views={model_cfg.num_views}, but data.camera_key gives {len(cams)} "
                                f"camera(s) {list(cams)}: pass +model.num_views={len(cams)}")


def _check_lerobot_model(src, d: dict, model_cfg: JOPATConfig, action_dim: int | None) -> int | None:
    """The data's action width, after refusing a model whose inputs disagree with the LeRobot source:
    ``model.action_dim`` (read from ``meta/info.json``, so before any decoding or track work),
    ``model.num_views`` (one per ``data.camera_key``) and ``model.state_dim`` (``data.state_key``'s width)."""
    from recipes.common.recipe_config import RecipeConfigError

    found = src.action_dim
    if found is not None:
        if action_dim is not None and int(action_dim) != found:
            raise RecipeConfigError(f"model.action_dim={action_dim}, but the LeRobot dataset {d['repo_id']} has "
                                    f"{found}-d actions ({src.action_key!r} in meta/info.json): leave "
                                    f"model.action_dim null to take it from the data")
        action_dim = found
    elif action_dim is None:
        raise RecipeConfigError(f"model.action_dim: the LeRobot dataset {d['repo_id']} has no actions to take "
                                f"it from; set model.action_dim")
    _check_num_views(model_cfg, src.camera_keys)
    if model_cfg.state_dim != src.state_dim:
        if src.state_key is None:
            raise RecipeConfigError(f"model.state_dim={model_cfg.state_dim} needs states: pass "
                                    f"+data.state_key=observation.state (the dataset's features: "
                                    f"{list(src.dataset.meta.features)}), or +model.state_dim=0")
        raise RecipeConfigError(f"model.state_dim={model_cfg.state_dim}, but data.state_key={src.state_key!r} "
                                f"holds {src.state_dim}-d states: pass +model.state_dim={src.state_dim}")
    return action_dim


def _check_libero_hdf5_model(src, model_cfg: JOPATConfig, action_dim: int | None) -> int:
    """The files' action width, after refusing a model whose inputs disagree with them: ``model.action_dim``,
    ``model.num_views`` (one per ``data.camera_key``) and ``model.state_dim`` (9 with ``data.state=true``)."""
    from recipes.common.recipe_config import RecipeConfigError

    found = src.action_dim
    if action_dim is not None and int(action_dim) != found:
        raise RecipeConfigError(f"model.action_dim={action_dim}, but the LIBERO files have {found}-d actions: leave "
                                f"model.action_dim null to take it from the data")
    _check_num_views(model_cfg, src.camera_keys)
    if model_cfg.state_dim != src.state_dim:
        hint = ("+data.state=true (the env's 9-d eef position, quaternion and gripper), or +model.state_dim=0"
                if not src.state else f"+model.state_dim={src.state_dim}")
        raise RecipeConfigError(f"model.state_dim={model_cfg.state_dim}, but the LIBERO data gives "
                                f"{src.state_dim}-d states: pass {hint}")
    return found


def _task_index(src, model_cfg: JOPATConfig):
    """``(task_names, {episode: task_index})`` of a multi-task source, else ``(None, None)``. Every window of
    multi-task data carries its task_index: in ``model.task_names`` when the model names them, else in the
    data's own task order (``src.tasks``), which the data reports (``TrainData.task_names``) so that the stage
    turns the learned task embedding on (``stages.model_config``)."""
    from recipes.common.recipe_config import RecipeConfigError

    names = task_names_for(src.tasks, model_cfg.task_names if model_cfg.task_conditioning != "none" else None)
    if not names:
        return None, None
    try:
        return names, src.task_index_map(names)
    except ValueError as err:
        raise RecipeConfigError(str(err)) from err


def make_folder_data(kind: str, d: dict, model_cfg: JOPATConfig, work_dir, batch_size: int, action_free: bool,
                     progress: bool = True, action_dim: int | None = None) -> TrainData:
    """Buffers from a folder of videos (``kind="video_folder"``, always action-free) or a local LeRobot v3
    dataset (``"lerobot"``); tracks from the source's default tracker (Lucas-Kanade), cached under
    ``work_dir/tracks``; ``d["tracker"]="cotracker3"`` with ``tracker_checkpoint`` (and ``tracker_repo_dir``,
    ``tracker_device``) uses CoTracker3 instead (``jopat_rl.tracks.cotracker``), as at paper scale.

    Windows: ``WindowSpec.from_config(model_cfg)``. ``action_dim`` is the user's ``model.action_dim``
    (None: not given). A LeRobot dataset's own action width is used (and a different ``action_dim``
    refused); a video folder has no actions, so its action-free windows need ``action_dim``.
    ``info["action_dim"]`` records the width the windows were built with.

    LeRobot options (``d``, the recipe's ``data.*``, checked by :func:`recipes.common.checks.check_data`):
    ``repo_id``, ``root``, ``camera_key`` (one key or a list: several cameras, the first one
    tracked; ``model.num_views`` must match), ``action_key``, ``state_key`` (``model.state_dim``
    must match its width), ``tasks`` and ``demos_per_task`` (episode subsets). Each window gets its
    episode's ``task_index``: in ``model.task_names`` for a task-conditioned model, else, for data of
    several tasks, in the dataset's task order (reported as ``info["task_names"]``).
    The track cache's folder names the tracked camera, so another camera never reuses its tracks.

    LIBERO demo files (``kind="libero_hdf5"``, :class:`~jopat_rl.data.libero_hdf5.LiberoHDF5Source`): ``files``
    (a suite folder, a file or a list), ``camera_key`` (``agentview_rgb`` by default, or a list with
    ``eye_in_hand_rgb``), ``state`` (the env's 9-d proprioception), ``replay`` (re-render the recorded
    states in LIBERO: frames at the model's size and exact ground-truth tracks) and ``demos_per_task`` (the
    first ``n`` demos of each file). Tasks as for LeRobot, from each file's language instruction."""
    from jopat_rl.data.sources import LeRobotSource, VideoFolderSource
    from jopat_rl.data.track_cache import recipe_source_name
    from jopat_rl.data.windows import WindowSpec
    from recipes.common.recipe_config import RecipeConfigError

    size = (model_cfg.image_size, model_cfg.image_size)
    spec = WindowSpec.from_config(model_cfg)
    task_names = task_index = None
    if kind == "video_folder":
        if action_dim is None:
            raise RecipeConfigError("model.action_dim: data.kind=video_folder holds no actions to take it from; set "
                                    "model.action_dim to the action size of the robot you will finetune on")
        if model_cfg.num_views != 1:
            raise RecipeConfigError(f"model.num_views={model_cfg.num_views}: data.kind=video_folder has one camera; "
                                    "pass +model.num_views=1")
        src, action_free = VideoFolderSource(d["folder"], size=size, fps=d.get("fps")), True
        name = recipe_source_name(kind, d["folder"])
    elif kind == "libero_hdf5":
        from jopat_rl.data.libero_hdf5 import LiberoHDF5Source, libero_hdf5_files

        files = libero_hdf5_files(d["files"])
        src = LiberoHDF5Source(files, camera=d.get("camera_key") or "agentview_rgb", size=size,
                               replay=bool(d.get("replay", False)), image_size=model_cfg.image_size,
                               state=bool(d.get("state", False)), demos_per_task=d.get("demos_per_task"))
        name = recipe_source_name(kind, d["files"] if isinstance(d["files"], str) else files[0])
        action_dim = _check_libero_hdf5_model(src, model_cfg, action_dim)
        task_names, task_index = _task_index(src, model_cfg)
    else:
        src = _open_lerobot(LeRobotSource, d, size)
        name = recipe_source_name(kind, d["repo_id"])
        action_dim = _check_lerobot_model(src, d, model_cfg, action_dim)
        task_names, task_index = _task_index(src, model_cfg)
    part = _folder_part(kind, name, d, src, model_cfg, spec, work_dir, action_free, task_index)
    data = make_train_data([part], spec, grid_size=model_cfg.track_grid[0], work_dir=work_dir, batch_size=batch_size,
                           action_dim=action_dim, task_names=task_names, progress=progress)
    data.info = _folder_info(kind, src, data, task_names)
    return data


def _open_lerobot(source_cls, d: dict, size):
    """The LeRobot source of ``data.*`` (``d``); a key the dataset lacks or a ``data.root`` that holds no
    complete dataset is a :class:`RecipeConfigError` (exit 2, no traceback). No download is suggested: the
    recipe reads local folders only, and a local ``repo_id`` is no hub id."""
    from recipes.common.recipe_config import RecipeConfigError

    try:
        return source_cls(d["repo_id"], d["root"], camera_key=d.get("camera_key"), size=size,
                          action_key=d.get("action_key", "action"), state_key=d.get("state_key"),
                          tasks=d.get("tasks"), demos_per_task=d.get("demos_per_task"))
    except KeyError as err:
        keys = {k: d.get(k) for k in ("camera_key", "action_key", "state_key") if d.get(k) is not None}
        raise RecipeConfigError(f"data.camera_key / action_key / state_key {keys}: {err.args[0]}") from None
    except FileNotFoundError as err:
        found = str(err).split(";")[0]  # what the folder lacks, without the source's download hint
        raise RecipeConfigError(f"data.root: {found}; expected a complete LeRobot v3 dataset folder (meta/info.json, "
                                f"meta/episodes/*.parquet, data/*/*.parquet), e.g. one written with "
                                f"LeRobotDataset.create(...) and finalize()") from None


def _folder_part(kind: str, name: str, d: dict, src, model_cfg: JOPATConfig, spec, work_dir, action_free: bool,
                 task_index) -> DataPart:
    """The one part of folder / LeRobot / LIBERO data: tracks keyed by content (dataset root + fingerprint,
    camera(s), tracker + parameters, grid, size, window spec), so another key gets its own folder, and
    ``extract_tracks`` re-checks the key stored inside."""
    from jopat_rl.data.track_cache import make_tracker, recipe_cache_dir, track_cache_key

    tracker = make_tracker(d.get("tracker"), checkpoint=d.get("tracker_checkpoint"),
                           repo_dir=d.get("tracker_repo_dir"), device=d.get("tracker_device") or "cpu")
    tracker = tracker if tracker is not None else src.default_tracker()
    grid = model_cfg.track_grid[0]
    key = track_cache_key(src, tracker, spec, grid)
    cache = recipe_cache_dir(work_dir, kind, name, src, tracker, spec, grid, key=key)
    return DataPart(src, cache, action_free=action_free, task_index=task_index, tracker=tracker, key=key)


def _folder_info(kind: str, src, data: TrainData, task_names) -> dict:
    """The report of a folder / LeRobot / LIBERO data build."""
    info = {"kind": kind, "windows": data.info["demo_windows"] + data.info["video_windows"],
            "frames": data.store.max_frames, "action_dim": int(data.action_dim), "episodes": len(src)}
    if kind in ("lerobot", "libero_hdf5"):
        info.update(cameras=list(src.camera_keys), state_dim=src.state_dim,
                    tasks=sorted({src.episode_task(e) for e in src.episode_ids()}))
        if kind == "lerobot":
            info["state_key"] = src.state_key
        if task_names:
            info["task_names"] = task_names  # the strings task_index indexes, in index order
    return info

"""Config checks shared by the recipes (model overrides, training stages, data, evaluation)."""

from __future__ import annotations

import os
from pathlib import Path

from jopat_rl.config import VARIANTS
from jopat_rl.envs.metaworld import METAWORLD_CAMERAS
from jopat_rl.loggers import LOGGERS, check_logger_available
from jopat_rl.training import TrainConfig

# model.preset: a JOPATConfig classmethod. "paper" is the paper's model with its pretrained encoders
# (checked here, before any data work: jopat_rl/pretrained_weights.py); "paper_architecture" the same shapes
# with weight-free stand-ins; "tiny" the CPU model.
PRESETS = ("tiny", "paper", "paper_architecture")

# A stage block (pretrain, finetune) holds TrainConfig fields (but seed, from the recipe's seed, and resume,
# always on) and the finetuning keys that are not optimisation.
_TRAIN_KEYS = tuple(k for k in TrainConfig.__dataclass_fields__ if k not in ("seed", "resume"))
_STAGE_KEYS = ("demo_fraction", "init_from", "use_ema")


def check_common(c) -> None:
    c.integer("seed", 0)
    c.device("device")
    kind = c.choice("logger", LOGGERS)
    if kind:
        try:
            check_logger_available(kind)
        except ValueError as e:
            c.add(f"logger: {e}")
    c.get("run_dir")


def check_model(c):
    """The recipe's ``JOPATConfig`` from ``model.*`` (None after recording the problems), with its
    pretrained weights checked (:func:`jopat_rl.pretrained_weights.check_weights`): every recipe that builds a
    model calls this first, so a missing weight stops it before any data or training work."""
    from omegaconf import OmegaConf

    from jopat_rl import JOPATConfig

    overrides = c.get("model")
    if overrides is None:
        return None
    overrides = OmegaConf.to_container(overrides, resolve=True)
    preset = overrides.pop("preset", "tiny")
    if overrides.get("action_dim", 0) is None:  # null: taken from the data (stages.model_config)
        overrides.pop("action_dim")
    if preset not in PRESETS:
        c.add(f"model.preset: expected one of {list(PRESETS)}, got {preset!r}")
        return None
    if overrides.get("variant", "joint") not in VARIANTS:
        c.add(f"model.variant: expected one of {list(VARIANTS)}, got {overrides.get('variant')!r}")
        return None
    import dataclasses

    fields = {f.name: f for f in dataclasses.fields(JOPATConfig)}
    for k, v in overrides.items():
        if k in fields and fields[k].type in ("int", int) and (isinstance(v, bool) or not isinstance(v, int)):
            c.add(f"model.{k}: expected an integer, got {v!r}")
            return None
        if k in ("depth", "hidden_dim", "num_heads", "action_dim", "image_size") and isinstance(v, int) and v < 1:
            c.add(f"model.{k}: expected an integer >= 1, got {v!r}")
            return None
    from jopat_rl.pretrained_weights import MissingWeightsError, check_weights

    try:
        model_cfg = getattr(JOPATConfig, preset)(**overrides)  # paper() checks its weights itself
        check_weights(model_cfg)  # and any other preset that names pretrained weights
        return model_cfg
    except MissingWeightsError as e:
        c.add(f"model (preset {preset}): {e}")
    except TypeError as e:
        c.add(f"model: {e} (model.* are JOPATConfig fields, see jopat_rl/config.py)")
    except ValueError as e:
        c.add(f"model: {e}")
    return None


def check_stage(c, name: str) -> None:
    """The ``name`` stage's settings, checked by :class:`~jopat_rl.training.TrainConfig` itself
    (:meth:`~jopat_rl.training.TrainConfig.field_problems`, named ``<name>.<field>``), and whether its global
    ``batch_size`` splits over the ``WORLD_SIZE`` processes torchrun starts."""
    from omegaconf import OmegaConf

    stage = c.get(name)
    if stage is None:
        return
    unknown = sorted(set(stage) - set(_TRAIN_KEYS) - set(_STAGE_KEYS))
    if unknown:
        c.add(f"{name}: unknown keys {unknown}; known: {sorted(_TRAIN_KEYS)}")
    given = {k: c.get(f"{name}.{k}") for k in _TRAIN_KEYS if k in stage}  # a ??? value is named by c.get
    given = {k: v for k, v in given.items() if not OmegaConf.is_missing(stage, k)}
    given = {k: list(v) if OmegaConf.is_list(v) else v for k, v in given.items()}
    tc = TrainConfig(**given)
    wrong = set()
    for key, value, what in tc.field_problems():
        wrong.add(key)
        c.add(f"{name}.{key}: expected {what}, got {value!r}")
    batch, accum = tc.batch_size, tc.grad_accumulation
    world = int(os.environ.get("WORLD_SIZE", "1"))  # torchrun's: known before the process group starts
    if batch is not None and not {"batch_size", "grad_accumulation"} & wrong and batch % (world * accum):
        c.add(f"{name}.batch_size={batch} is the global batch: it must split evenly over WORLD_SIZE={world} "
              f"process(es) x {name}.grad_accumulation={accum}, but {batch} % {world * accum} = "
              f"{batch % (world * accum)}")


# The data.* options each data.kind reads; every other data.* key is refused. The recipes' config
# files hold the Meta-World (and synthetic) defaults whatever the kind, so those keys are allowed
# everywhere; a kind simply does not read the others' options.
DATA_COMMON = ("kind", "latent_cache")
# the point tracker of folder / LeRobot data (recipes.common.builders.make_folder_data)
TRACKER_OPTIONS = ("tracker", "tracker_checkpoint", "tracker_repo_dir", "tracker_device")
DATA_OPTIONS = {
    "metaworld": ("task", "num_demos", "video_tasks", "videos_per_task", "steps", "camera", "noise", "seed"),
    "synthetic": ("num_samples", "seed"),
    "video_folder": ("folder", "fps", *TRACKER_OPTIONS),
    "lerobot": ("repo_id", "root", "camera_key", "action_key", "state_key", "tasks", "demos_per_task",
                *TRACKER_OPTIONS),
    "libero_hdf5": ("files", "camera_key", "state", "replay", "demos_per_task", *TRACKER_OPTIONS),
}
LATENT_CACHE = (True, False, "auto")


def _opt(key: str, c) -> str:
    """How to set ``data.<key>`` from the command line: ``+data.key=`` when the config lacks it (Hydra)."""
    return f"data.{key}=" if c.get(f"data.{key}", _ABSENT) is not _ABSENT else f"+data.{key}="


_ABSENT = object()


def _check_lerobot(c) -> None:
    for key in ("repo_id", "root"):
        if c.get(f"data.{key}", _ABSENT) is _ABSENT:
            c.add(f"data.{key}: missing; data.kind=lerobot needs it: pass {_opt(key, c)}..."
                  + (" (a local LeRobot v3 dataset folder)" if key == "root" else " (e.g. local/my_dataset)"))
    if c.get("data.root", _ABSENT) is not _ABSENT:
        c.path("data.root", "dir", " (a local LeRobot v3 dataset folder; nothing is downloaded)")
    _check_camera_keys(c)
    for key in ("action_key", "state_key"):
        v = c.get(f"data.{key}", None)
        if v is not None and not isinstance(v, str):
            c.add(f"data.{key}: expected a feature name (e.g. observation.state) or null, got {v!r}")
    tasks = c.get("data.tasks", None)
    if tasks is not None and (isinstance(tasks, str) or not all(isinstance(t, str) for t in tasks) or not len(tasks)):
        c.add(f"data.tasks: expected a non-empty list of task strings (or null: all tasks), got {tasks!r}")
    if c.get("data.demos_per_task", None) is not None:
        c.integer("data.demos_per_task", 1)


def _check_camera_keys(c) -> None:
    cams = c.get("data.camera_key", None)
    if cams is not None and not isinstance(cams, str):
        cams = list(cams)
        if not cams or not all(isinstance(k, str) for k in cams) or len(set(cams)) != len(cams):
            c.add(f"data.camera_key: expected a camera key or a list of distinct keys, e.g. "
                  f"'[observation.images.front,observation.images.wrist]', got {cams}")


def _check_libero_hdf5(c) -> None:
    files = c.get("data.files", _ABSENT)
    if files is _ABSENT or files is None:
        c.add(f"data.files: missing; data.kind=libero_hdf5 needs it: pass {_opt('files', c)}... (a LIBERO suite "
              "folder of .hdf5 demo files, one file, or a list of files)")
    else:
        for f in ([files] if isinstance(files, str) else list(files)):
            if not isinstance(f, str) or not Path(f).exists():
                c.add(f"data.files: {f!r} does not exist (expected a folder of LIBERO .hdf5 files or a file)")
    _check_camera_keys(c)
    for key in ("state", "replay"):
        v = c.get(f"data.{key}", None)
        if v is not None and not isinstance(v, bool):
            c.add(f"data.{key}: expected true or false, got {v!r}")
    if c.get("data.demos_per_task", None) is not None:
        c.integer("data.demos_per_task", 1)


def check_data(c, need_demos: bool = True, need_video: bool = False) -> None:
    data = c.get("data", {}) or {}
    has_kind = "kind" in data
    kind = c.choice("data.kind", tuple(DATA_OPTIONS)) if has_kind else "metaworld"
    if kind is None:
        return
    allowed = set(DATA_COMMON).union(*DATA_OPTIONS.values())
    unknown = sorted(set(data) - allowed)
    if unknown:
        c.add(f"data: unknown option(s) {unknown}; data.kind={kind} reads {sorted(DATA_COMMON + DATA_OPTIONS[kind])}")
    if "latent_cache" in data and data["latent_cache"] not in LATENT_CACHE:
        c.add(f"data.latent_cache: expected one of [true, false, auto], got {data['latent_cache']!r}")
    if kind == "synthetic":
        c.integer("data.num_samples", 1)
        c.integer("data.seed", 0)
        return
    if kind == "video_folder":
        c.path("data.folder", "dir", " (a folder of .mp4 videos for action-free pretraining)")
        c.integer("data.fps", 1)
        return
    if kind == "lerobot":
        _check_lerobot(c)
        return
    if kind == "libero_hdf5":
        _check_libero_hdf5(c)
        return
    c.metaworld_tasks("data.task")
    c.metaworld_tasks("data.video_tasks")
    c.integer("data.num_demos", 1 if need_demos else 0)
    c.integer("data.videos_per_task", 1 if need_video else 0)
    c.integer("data.steps", 21)
    c.choice("data.camera", METAWORLD_CAMERAS)
    c.number("data.noise", 0)
    c.integer("data.seed", 0)
    c.get("work_dir")
    if need_video:
        tasks = c.get("data.video_tasks")
        if tasks is not None and len(tasks) == 0:
            c.add("data.video_tasks: pretraining needs at least one action-free video task")


def check_eval(c) -> None:
    seeds = c.get("eval.seeds")
    if seeds is not None and (len(seeds) == 0 or not all(isinstance(s, int) and s >= 0 for s in seeds)):
        c.add(f"eval.seeds: expected a non-empty list of integers >= 0, got {list(seeds)}")
    c.integer("eval.episodes", 1)
    c.integer("eval.max_steps", 1)
    c.integer("eval.baseline_episodes", 1)
    for key in ("eval.track_episodes", "eval.track_every"):  # optional: the held-out windows of track_metrics
        if c.get(key, None) is not None:
            c.integer(key, 1)
    dseed = c.get("data.seed", None)
    if seeds is not None and dseed is not None and dseed in list(seeds):
        c.add(f"eval.seeds: {list(seeds)} contains the training data seed {dseed}; evaluation seeds must be held out")


def train_config(stage, seed: int):
    """The stage's :class:`~jopat_rl.training.TrainConfig` (``batch_size`` included: the global batch);
    the other keys of a stage (``demo_fraction``, ``init_from``, ``use_ema``) are not optimisation."""
    from omegaconf import OmegaConf

    d = OmegaConf.to_container(stage, resolve=True)
    d = {k: v for k, v in d.items() if k not in _STAGE_KEYS}
    return TrainConfig.from_mapping({**d, "seed": seed})

"""The stages the recipes chain: data, pretraining, finetuning, evaluation, report.

Each stage is a plain function over an OmegaConf config, so ``quickstart`` (all stages),
``pretrain``, ``finetune``, ``evaluate`` and ``ablate`` share one implementation.
"""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl._utils import timeit

from jopat_rl.devices import make_generator, module_device, resolve_device
from jopat_rl.training.distributed import DistInfo
from recipes.common import builders, report
from recipes.common.checks import train_config


def make_data(cfg, *, demos: bool = True, videos: bool = True, batch_size: int, progress: bool = True):
    """The :class:`~jopat_rl.data.builder.TrainData` of ``data.kind``: ``metaworld`` (default, no download),
    ``synthetic``, ``video_folder`` (action-free, LK tracks), ``lerobot`` (demonstrations, LK tracks) or
    ``libero_hdf5`` (LIBERO's demo files: LK tracks, or exact simulator tracks with ``data.replay=true``).

    The windows are cut to the shapes of :func:`data_shapes`; the data reports its own action and state
    widths and task names, from which :func:`model_config` then builds the model's config. Synthetic data
    has no action size of its own; it is made with ``model.action_dim`` or the preset's."""
    from jopat_rl.data.windows import WindowSpec

    d = cfg.data
    kind = d.get("kind", "metaworld")
    shapes = data_shapes(cfg)
    if kind == "synthetic":
        return builders.make_synthetic_data(shapes, int(d.get("num_samples", 64)), batch_size, seed=d.seed)
    if kind in ("video_folder", "lerobot", "libero_hdf5"):
        with timeit("data"):
            return _latents(cfg, builders.make_folder_data(
                kind, dict(OmegaConf.to_container(d, resolve=True)), shapes, cfg.work_dir, batch_size,
                action_free=not demos, progress=progress, action_dim=user_action_dim(cfg)), shapes, progress)
    with timeit("data"):
        task = d.task if isinstance(d.task, str) or d.task is None else list(d.task)
        return _latents(cfg, builders.make_metaworld_data(
            task=task if demos else None, num_demos=d.num_demos if demos else 0,
            video_tasks=list(d.video_tasks) if videos else [], videos_per_task=d.videos_per_task if videos else 0,
            steps=d.steps, camera=d.camera, image_size=shapes.image_size, grid_size=shapes.track_grid[0],
            work_dir=cfg.work_dir, batch_size=batch_size, spec=WindowSpec.from_config(shapes), seed=d.seed,
            noise=d.noise, progress=progress,
            task_names=list(shapes.task_names) if shapes.task_conditioning != "none" else None), shapes, progress)


def _latents(cfg, data, shapes, progress: bool):
    """``data.latent_cache`` (true | false | auto): the buffers give ``future_latent`` from the latent cache
    under ``work_dir/latents`` (:func:`~jopat_rl.data.latent_cache.attach_latent_cache`)."""
    from jopat_rl.data.latent_cache import attach_latent_cache

    return attach_latent_cache(data, shapes, Path(cfg.work_dir) / "latents", progress=progress,
                               enabled=cfg.data.get("latent_cache", "auto"), device=cfg.get("device", None))


def user_action_dim(cfg) -> int | None:
    """``model.action_dim`` as the user gave it; ``None`` when absent or null (then: from the data)."""
    model = cfg.get("model") or {}
    return model.get("action_dim", None)


def resolve_action_dim(cfg, data) -> tuple[int, str]:
    """``(action_dim, where it came from)``: ``model.action_dim`` if the user gave it, else the data's
    (``TrainData.action_dim``, the width its windows were cut with).

    A user-given value that disagrees with the data's actions is refused, naming both."""
    from recipes.common.recipe_config import RecipeConfigError

    given, found = user_action_dim(cfg), getattr(data, "action_dim", None)
    kind = cfg.data.get("kind", "metaworld")
    if given is not None and found is not None and int(given) != found:
        raise RecipeConfigError(f"model.action_dim={given}, but the data (data.kind={kind}) has {found}-d actions: "
                                f"leave model.action_dim null to take it from the data, or use {given}-d data")
    if given is not None:
        return int(given), f"model.action_dim={given}"
    if found is None:
        raise RecipeConfigError(f"model.action_dim: the data (data.kind={kind}) holds no actions to take it from; "
                                f"set model.action_dim to the action size of the robot")
    return int(found), f"the data (data.kind={kind}, {found}-d actions)"


def _user_model(cfg, extra: dict) -> tuple[str, dict]:
    """``(preset, settings)`` of ``cfg.model`` with ``extra`` on top; a null ``action_dim`` is left out."""
    d = {**OmegaConf.to_container(cfg.model, resolve=True), **extra}
    preset = d.pop("preset", "tiny")
    if d.get("action_dim", 0) is None:
        d.pop("action_dim")
    return preset, d


def data_shapes(cfg, **extra):
    """``JOPATConfig.<model.preset>(**model)`` as the data sees it: image size, track grid, windows, views,
    state width and task names, the shapes the data is cut to. ``preset`` is ``tiny`` (default, CPU) or
    ``paper``. Its ``action_dim`` is not read (a null ``model.action_dim`` leaves the preset's): the model's
    own config is :func:`model_config`, built once the data says its action width."""
    from jopat_rl import JOPATConfig

    preset, d = _user_model(cfg, extra)
    return getattr(JOPATConfig, preset)(**d)


def model_config(cfg, data, **extra):
    """The model's ``JOPATConfig``, built once from the user's ``model.*`` (and ``extra``) and ``data``'s
    facts: ``action_dim`` from the data unless ``model.action_dim`` is given (:func:`resolve_action_dim`),
    and the task conditioning resolved against the data's task names (:func:`task_conditioning`)."""
    from jopat_rl import JOPATConfig

    preset, d = _user_model(cfg, extra)
    d["action_dim"] = resolve_action_dim(cfg, data)[0]
    default = JOPATConfig.__dataclass_fields__
    d.update(task_conditioning(cfg, data, d.get("task_conditioning", default["task_conditioning"].default),
                               d.get("task_names", default["task_names"].default)))
    return getattr(JOPATConfig, preset)(**d)


def task_conditioning(cfg, data, mode: str, task_names) -> dict:
    """The changes to a model's ``task_conditioning`` / ``task_names`` (``mode`` / ``task_names`` so far) that
    ``data``'s task names (``TrainData.task_names``) call for; ``{}``: none.

    The learned task embedding is the default for multi-task data: with ``model.task_conditioning`` not
    given, data holding two or more tasks gets ``task_conditioning="embedding"`` and ``task_names`` from
    the data, single-task data (or data that names no tasks) keeps ``"none"``. A given ``task_conditioning``
    (``embedding``, ``text`` or ``none``) is kept; empty ``model.task_names`` are filled from the data, and
    given ones that differ from the data's are refused, naming both."""
    from recipes.common.recipe_config import RecipeConfigError

    names = getattr(data, "task_names", None)
    if names is None:
        return {}
    names = [str(n) for n in names]
    given = cfg.get("model") or {}
    mode = mode if "task_conditioning" in given else ("embedding" if len(names) > 1 else "none")
    if mode == "none":
        return {"task_conditioning": "none"}
    if not task_names:
        return {"task_conditioning": mode, "task_names": tuple(names)}
    if list(task_names) != names:
        raise RecipeConfigError(f"model.task_names: {list(task_names)[:3]}... ({len(task_names)}) "
                                f"differ from the data's task strings {names[:3]}... ({len(names)}); leave "
                                f"model.task_names empty to take them from the data")
    return {}


def stage_device(cfg, dist_info: DistInfo = DistInfo()) -> torch.device:
    """The recipe's ``device`` (``auto`` when absent) in this process; under torchrun with CUDA,
    ``auto`` / ``cuda`` is ``cuda:LOCAL_RANK`` (:func:`jopat_rl.devices.resolve_device`)."""
    return resolve_device(cfg.get("device", "auto"), local_rank=dist_info.local_rank if dist_info.enabled else None)


def ddp_backend(cfg) -> str:
    """``ddp.backend``, with ``auto`` following the device: NCCL for CUDA, gloo for the CPU (so
    ``device=cpu`` under torchrun on a GPU machine does not start NCCL for CPU tensors)."""
    backend = (cfg.get("ddp") or {}).get("backend", "auto")
    if backend != "auto":
        return backend
    return "nccl" if stage_device(cfg).type == "cuda" else "gloo"


def _sized(sample, batch_size: int):
    """``sample()`` returning exactly ``batch_size`` elements: a buffer shared by two stages is built
    for the larger batch, so each stage asks for its own."""
    def fn():
        with warnings.catch_warnings():  # the buffer's own batch_size is overridden on purpose
            warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
            return sample(batch_size)

    return fn


def make_logger(cfg, name: str, dist_info: DistInfo = DistInfo()):
    """The torchrl logger of ``cfg.logger`` under ``run_dir/logs/<name>`` (on the main process only)."""
    from jopat_rl.loggers import make_logger as _make_logger

    return _make_logger(cfg.logger, cfg.run_dir, name) if dist_info.is_main else None


def make_train_config(cfg, stage: str):
    """The :class:`~jopat_rl.training.TrainConfig` of ``cfg.<stage>`` (``pretrain`` or ``finetune``), validated
    by ``TrainConfig`` itself."""
    return train_config(cfg[stage], cfg.seed)


def make_pretrain_model(cfg, data, dist_info: DistInfo = DistInfo(), model_cfg=None):
    """The freshly initialised model of action-free pretraining (``model.*``, ``action_dim`` and task
    conditioning from ``data``; ``model_cfg`` replaces ``model.*``), on the stage's device."""
    model_cfg = model_cfg or model_config(cfg, data)
    return builders.make_model(model_cfg, seed=cfg.seed, device=stage_device(cfg, dist_info))


def make_finetune_model(cfg, data, init_from=None, dist_info: DistInfo = DistInfo(), model_cfg=None):
    """The model finetuning starts from: ``init_from`` loaded strictly
    (:func:`~jopat_rl.training.checkpoint.init_from_checkpoint`), except the groups in ``init_from_reinit``
    (``[action]``: the action layers of another robot, e.g. DROID -> LIBERO) and a fresh task embedding when
    the checkpoint had no task conditioning (both printed); the normalisers fitted on the demonstrations."""
    model_cfg, action_dim_from = model_cfg or model_config(cfg, data), resolve_action_dim(cfg, data)[1]
    use_ema = bool(cfg.finetune.get("use_ema", True))
    return builders.make_model(model_cfg, init_from=init_from, use_ema=use_ema, demo_actions=data.demo_actions,
                               seed=cfg.seed, action_dim_from=action_dim_from, device=stage_device(cfg, dist_info),
                               demo_states=getattr(data, "demo_states", None),
                               init_from_reinit=list(cfg.get("init_from_reinit") or []))


def make_loss(cfg, model, data=None):
    """The training objective: :class:`~jopat_rl.objectives.JOPATLoss` over ``model``, its coefficients
    (``lambda_action=``, ``lambda_latent=``, ``lambda_track=``, ``lambda_visibility=``) left at their
    defaults, the parts' loss weights, which the recipes set through ``model.lambda_*``; windows cut for
    another config than the model's (``data.spec``) are refused."""
    from jopat_rl.objectives import JOPATLoss

    return JOPATLoss(model, window_spec=getattr(data, "spec", None))


def make_sampler(cfg, data, stage: str, train_cfg, dist_info: DistInfo = DistInfo()):
    """``sample()`` of this process's micro-batch (``batch_size`` is global: each process samples its share):
    action-free video for ``pretrain``; demonstrations for ``finetune``, mixed with video when
    ``finetune.demo_fraction < 1`` (every sample of a video window has ``is_action_free=True``)."""
    micro = train_cfg.micro_batch_size(dist_info.world_size)
    if stage == "pretrain":
        return _sized(data.sampler("video"), micro)
    frac = float(cfg.finetune.get("demo_fraction", 1.0))
    return _sized(data.sampler("mixed" if frac < 1.0 else "demo", demo_fraction=frac, batch_size=micro), micro)


def fit(cfg, stage: str, model, sampler, train_cfg, run_dir: Path, *, loss, optimizer, logger=None,
        dist_info: DistInfo = DistInfo(), progress: bool = True):
    """:func:`jopat_rl.training.train` of one stage with the recipe's parts (``optimizer``: the pair of
    :func:`~jopat_rl.training.make_optimizer`); the resolved recipe config goes into every checkpoint."""
    from jopat_rl.training import train

    opt, lr_schedule = optimizer
    with timeit(stage):
        return train(model, sampler, train_cfg, run_dir, name=stage, logger=logger, dist_info=dist_info,
                     recipe_config=OmegaConf.to_container(cfg, resolve=True), progress=progress, loss_module=loss,
                     optimizer=opt, lr_schedule=lr_schedule)


def pretrain(cfg, data, run_dir: Path, logger=None, dist_info: DistInfo = DistInfo(), model_cfg=None,
             progress: bool = True):
    """Action-free pretraining: every sample has ``is_action_free=True`` (action branch masked)."""
    from jopat_rl.training import make_optimizer

    train_cfg = make_train_config(cfg, "pretrain")
    model = make_pretrain_model(cfg, data, dist_info, model_cfg)
    loss = make_loss(cfg, model, data)
    optimizer = make_optimizer(model, train_cfg)
    sampler = make_sampler(cfg, data, "pretrain", train_cfg, dist_info)
    return fit(cfg, "pretrain", model, sampler, train_cfg, run_dir, loss=loss, optimizer=optimizer, logger=logger,
               dist_info=dist_info, progress=progress)


def finetune(cfg, data, run_dir: Path, init_from=None, logger=None, dist_info: DistInfo = DistInfo(), model_cfg=None,
             progress: bool = True):
    """All branches on demonstrations, optionally mixed with action-free video (``finetune.demo_fraction``),
    from ``init_from`` (:func:`make_finetune_model`)."""
    from jopat_rl.training import make_optimizer

    train_cfg = make_train_config(cfg, "finetune")
    model = make_finetune_model(cfg, data, init_from, dist_info, model_cfg)
    loss = make_loss(cfg, model, data)
    optimizer = make_optimizer(model, train_cfg)
    sampler = make_sampler(cfg, data, "finetune", train_cfg, dist_info)
    return fit(cfg, "finetune", model, sampler, train_cfg, run_dir, loss=loss, optimizer=optimizer, logger=logger,
               dist_info=dist_info, progress=progress)


def save_ema(res, run_dir: Path) -> dict:
    """The EMA weights of a training result as ``run_dir/model_ema.pt`` (``save``) and ``run_dir/model_ema/``
    (``save_pretrained``: safetensors + JSON, nothing pickled, the format to share); their paths."""
    res.sampling_model.save(run_dir / "model_ema.pt")
    res.sampling_model.save_pretrained(run_dir / "model_ema")
    return {"model_ema": str(run_dir / "model_ema.pt"), "model_ema_dir": str(run_dir / "model_ema")}


def evaluate_model(cfg, model, video_dir: Path | None = None, progress: bool = False):
    """Success on the held-out ``eval.seeds`` (``eval.episodes`` per seed) with the EMA model, sampled on
    the model's device (the envs stay on the CPU)."""
    from jopat_rl.evaluation import evaluate

    factory = builders.make_eval_env_factory(model.cfg, cfg.data.camera, cfg.eval.max_steps)
    policy = builders.make_policy(model, seed=cfg.seed)
    with timeit("evaluate"):
        rep = evaluate(policy, factory, episodes=cfg.eval.episodes, seeds=list(cfg.eval.seeds), tasks=[cfg.data.task],
                       num_envs=int(cfg.eval.get("num_envs", 1)), parallel=False, progress=progress,
                       frames_per_batch=int(cfg.eval.max_steps))
    return rep[cfg.data.task]


def baselines(cfg):
    with timeit("baselines"):
        return builders.evaluate_baselines(cfg.data.task, list(cfg.eval.seeds), cfg.eval.episodes, cfg.eval.max_steps,
                                           random_episodes=cfg.eval.baseline_episodes)


def held_out_windows(cfg, model_cfg):
    """Every window (all anchors) of one held-out expert episode for each of the first
    ``eval.track_episodes`` (default 1) seeds of ``eval.seeds``, with ground-truth tracks."""
    from jopat_rl.data.windows import WindowSpec

    seeds = [int(s) for s in cfg.eval.seeds][:int(cfg.eval.get("track_episodes", 1))]
    with timeit("held_out_windows"):
        return builders.held_out_windows(cfg.data.task, cfg.data.camera, model_cfg.image_size,
                                         model_cfg.track_grid[0], cfg.data.steps, seeds, cfg.work_dir,
                                         spec=WindowSpec.from_config(model_cfg))


def track_metrics(cfg, model, windows=None) -> dict | None:
    """Sampled-track metrics (:func:`~jopat_rl.evaluation.sampled_track_metrics`) of ``model`` on every
    ``eval.track_every``-th (default 4) anchor of :func:`held_out_windows` (or of ``windows``); one
    sample per window, seeded with ``cfg.seed``. ``None`` for a variant without tracks."""
    from jopat_rl.evaluation import sampled_track_metrics

    if not model.cfg.has_track:
        return None
    windows = held_out_windows(cfg, model.cfg) if windows is None else windows
    every = int(cfg.eval.get("track_every", 4))
    scored = windows[windows["step"] % every == 0]
    with timeit("track_metrics"):
        m = sampled_track_metrics(model, scored, generator=make_generator(module_device(model), int(cfg.seed)))
    return {**m, "seeds": sorted(set(scored["seed"].tolist())), "every": every}


def track_summary(m: dict | None) -> str:
    """The report's one line on the sampled tracks (see :func:`~jopat_rl.evaluation.format_track_metrics`)."""
    from jopat_rl.evaluation import format_track_metrics

    if m is None:
        return "tracks: none (this variant predicts no tracks)"
    return f"tracks (held-out, {m['windows']} windows): {format_track_metrics(m)}"


def write_report(cfg, run_dir: Path, model, results: dict, histories: dict, extra: dict | None = None,
                 video: bool = True) -> dict:
    """metrics.json (with ``track_metrics``), loss_curves.png, success_table.md, tracks_heldout.png,
    track_error.png, rollout.mp4."""
    run_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    files["loss_curves"] = str(report.plot_loss_curves(histories, run_dir / "loss_curves.png",
                                                       title=f"JOPAT tiny on {cfg.data.task}"))
    tracks = None
    if model.cfg.has_track:
        windows = held_out_windows(cfg, model.cfg)
        tracks = track_metrics(cfg, model, windows)
        first = windows[windows["seed"] == int(cfg.eval.seeds[0])]
        win = first[min(int(cfg.eval.get("overlay_anchor", 10)), first.batch_size[0] - 1)]
        p = report.plot_track_overlay(model, win, run_dir / "tracks_heldout.png",
                                      title=f"{cfg.data.task}, held-out seed {cfg.eval.seeds[0]}")
        files["tracks_heldout"] = str(p)
        files["track_error"] = str(report.plot_track_error(tracks, run_dir / "track_error.png",
                                                           title=f"{cfg.data.task}, held-out seeds {tracks['seeds']}"))
    table = report.success_table(results)
    text = f"Held-out seeds {list(cfg.eval.seeds)}, {cfg.eval.max_steps} steps max per episode.\n\n{table}\n"
    if tracks is not None:
        every, size = tracks["every"], tracks["image_size"]
        text += (f"\nSampled tracks of the EMA model on held-out expert windows (seeds {tracks['seeds']}, anchors "
                 f"t = 0, {every}, {2 * every}, ..., one sample each); error on GT-visible points, TAP-Vid "
                 f"δ_avg / OA / AJ with thresholds {tracks['thresholds_px']} px at {size}x{size} (1-16 px at "
                 f"256x256):\n\n{report.track_table({'JOPAT (tiny, EMA)': tracks})}\n")
    (run_dir / "success_table.md").write_text(text)
    files["success_table"] = str(run_dir / "success_table.md")
    if video:
        factory = builders.make_eval_env_factory(model.cfg, cfg.data.camera, cfg.eval.max_steps)
        env = factory(task=cfg.data.task, seed=int(cfg.eval.seeds[0]))
        try:
            files["rollout_video"] = report.record_rollout_video(builders.make_policy(model, seed=cfg.seed), env,
                                                                 run_dir / "rollout.mp4", cfg.eval.max_steps)
        finally:
            env.close()
    metrics = {
        "task": cfg.data.task,
        "eval_seeds": list(cfg.eval.seeds),
        "results": {k: v.as_dict() for k, v in results.items()},
        "track_metrics": tracks,
        "train": {k: {"steps": len(h), "final_loss_mean_last50": (sum(r["loss"] for r in h[-50:]) / max(1, len(h[-50:])))
                      if h else None} for k, h in histories.items()},
        "timings_s": {k: round(v, 1) for k, v in timeit.todict(percall=False).items()},
        "files": files,
        "config": OmegaConf.to_container(cfg, resolve=True),
        **(extra or {}),
    }
    report.write_json(run_dir / "metrics.json", metrics)
    files["metrics"] = str(run_dir / "metrics.json")
    return metrics


def summary_lines(results: dict) -> list[str]:
    out = []
    for name, r in results.items():
        lo, hi = r.ci95
        out.append(f"  {name:<22} {100 * r.success_rate:5.1f}%  95% CI [{100 * lo:5.1f}, {100 * hi:5.1f}]  "
                   f"({r.successes}/{r.episodes}, mean length {r.mean_length:.0f})")
    return out


def set_threads(cfg) -> None:
    n = int(cfg.get("num_threads", 0) or 0)
    if n > 0:
        torch.set_num_threads(n)


@contextlib.contextmanager
def distributed(cfg):
    """The process group of a training recipe (one process without torchrun), as its ``DistInfo``; the
    torch threads set and the ``timeit`` timings reset first. The group is torn down however the run ends."""
    from jopat_rl.training import cleanup_distributed, init_distributed

    timeit.reset()
    set_threads(cfg)
    dist_info = init_distributed(ddp_backend(cfg))
    try:
        yield dist_info
    finally:
        cleanup_distributed()

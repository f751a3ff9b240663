"""``make_*`` builders and the config check of the evaluation recipe."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from recipes.common import checks
from recipes.common.recipe_config import Checker


def validate(cfg) -> None:
    c = Checker(cfg, "recipes/evaluate/config.yaml")
    checks.check_common(c)
    c.path("checkpoint", "file_or_dir",
           " (model_ema/ or model_ema.pt from a pretrain/finetune run, or checkpoints/ckpt_*.pt)")
    kind = c.choice("env.kind", ("metaworld", "libero", "so101"))
    if kind == "metaworld":
        c.metaworld_tasks("env.tasks", allow_empty=False)
        from jopat_rl.envs.metaworld import METAWORLD_CAMERAS

        cams = c.get("env.camera")
        cams = [cams] if isinstance(cams, str) else list(cams or [])
        bad = [x for x in cams if x not in METAWORLD_CAMERAS]
        if bad or not cams:
            c.add(f"env.camera: expected one of {list(METAWORLD_CAMERAS)} or a list of them (one per model view, "
                  f"e.g. [corner, gripperPOV] for num_views=2), got {cams!r}")
    if kind in ("metaworld", "so101"):
        c.integer("env.max_steps", 1)
    if kind == "libero":
        from jopat_rl.envs.libero import LIBERO_MAX_STEPS

        suites = c.get("env.suites") or {}
        bad = [s for s in suites.values() if s not in LIBERO_MAX_STEPS]
        if bad or not suites:
            c.add(f"env.suites: expected a mapping column -> one of {sorted(LIBERO_MAX_STEPS)}, got {dict(suites)}")
    seeds = c.get("eval.seeds")
    if seeds is not None and (not len(seeds) or not all(isinstance(s, int) for s in seeds)):
        c.add(f"eval.seeds: expected a non-empty list of integers, got {list(seeds)}")
    c.integer("eval.episodes", 1)
    c.integer("eval.num_envs", 1)
    c.integer("eval.num_workers", 1)
    if kind == "libero" and isinstance(c.get("eval.episodes"), int) and c.get("eval.episodes") > 50:
        c.add(f"eval.episodes: LIBERO has 50 fixed init states per task, got {c.get('eval.episodes')}")
    if c.get("model.action_dim", None) is not None:
        c.integer("model.action_dim", 1)
    c.raise_if_any()


def make_model(cfg):
    """The checkpoint's model on the recipe's ``device``; a user-given ``model.action_dim`` that differs from the
    checkpoint's is refused, and a missing pretrained weight (the paper preset's SDXL VAE / ResNet-18) is named
    before any env work."""
    from jopat_rl.pretrained_weights import MissingWeightsError
    from jopat_rl.training import load_world_model
    from recipes.common.recipe_config import RecipeConfigError
    from recipes.common.stages import stage_device

    # model.latent_encoder_path / model.encoder_weights (null: the paths the checkpoint recorded)
    paths = {k: (cfg.get("model") or {}).get(k, None) for k in ("latent_encoder_path", "encoder_weights")}
    try:  # the model checks its pretrained weights before loading any (jopat_rl.pretrained_weights.check_weights)
        model = load_world_model(cfg.checkpoint, use_ema=bool(cfg.use_ema),
                                 **{k: v for k, v in paths.items() if v is not None}).to(stage_device(cfg))
    except MissingWeightsError as err:
        raise RecipeConfigError(f"checkpoint {cfg.checkpoint}: {err}\n(model.latent_encoder_path and "
                                f"model.encoder_weights override the paths the checkpoint recorded)") from err
    given = (cfg.get("model") or {}).get("action_dim", None)
    if given is not None and int(given) != model.cfg.action_dim:
        raise RecipeConfigError(f"model.action_dim: the checkpoint {cfg.checkpoint} has action_dim="
                                f"{model.cfg.action_dim}, but model.action_dim={given} was given")
    return model


def check_action_dim(factory, model, checkpoint):
    """Wrap an env factory so that an env whose actions are not ``model.cfg.action_dim``-d is refused
    (the env is the data an evaluation runs on)."""
    return CheckedFactory(factory, int(model.cfg.action_dim), str(checkpoint))


# The factories are small picklable classes, not closures: the parallel evaluator builds the envs in its
# worker processes (jopat_rl.evaluation.workers), which receive the factory by pickling.
@dataclass
class CheckedFactory:
    """``factory(**kwargs)``, refusing an env whose action size is not the checkpoint's ``action_dim``."""

    factory: Callable
    action_dim: int
    checkpoint: str

    def __call__(self, **kwargs):
        from recipes.common.recipe_config import RecipeConfigError

        env = self.factory(**kwargs)
        found = int(env.action_spec.shape[-1])
        if found != self.action_dim:
            env.close()
            raise RecipeConfigError(f"model.action_dim: the checkpoint {self.checkpoint} has action_dim="
                                    f"{self.action_dim}, but the env ({kwargs}) takes {found}-d actions")
        return env


def _camera(camera):
    """``env.camera`` as the factory takes it: a name, or a plain list of names (several views)."""
    return camera if isinstance(camera, str) else [str(c) for c in camera]


@dataclass
class MetaWorldFactory:
    """Meta-World with the training frames' convention at the model's resolution (``builders.make_eval_env_factory``)."""

    model_cfg: object
    camera: str | list  # one camera, or one per model view (view 0 is the tracked one)
    max_steps: int

    def __call__(self, task: str, seed: int | None = None):
        from recipes.common import builders

        return builders.make_eval_env_factory(self.model_cfg, self.camera, self.max_steps)(task=task, seed=seed)


@dataclass
class LiberoFactory:
    """``"<suite>:<task_id>"`` -> ``make_libero_env`` at the model's resolution, the suite's step limit
    (``max_steps=None``) and 10 settle steps; one multi-task model for every task of the suites: a
    task-conditioned model gets this task's ``task_index`` from the env (its instruction's index in
    ``model_cfg.task_names``). The init state walks the 50 fixed ones (``"cycle"``); the parallel evaluator
    fixes it per episode (:func:`jopat_rl.evaluation.libero_init_state`)."""

    model_cfg: object
    max_steps: int | None = None

    def __call__(self, task: str, seed: int | None = None):
        from jopat_rl.envs.libero import make_libero_env

        suite, task_id = task.rsplit(":", 1)
        return make_libero_env(suite, int(task_id), image_size=self.model_cfg.image_size, max_steps=self.max_steps,
                               config=self.model_cfg)  # its transforms hold InitTracker


@dataclass
class SO101Factory:
    """SO-101 sim at the model's resolution with the two-frame history (and the task's ``task_index``)."""

    model_cfg: object
    max_steps: int

    def __call__(self, task: str, seed: int | None = None):
        from jopat_rl.envs.so101 import make_so101_env
        from jopat_rl.transforms import task_transforms

        env = make_so101_env(task, seed=seed, image_size=self.model_cfg.image_size, frame_history=2,
                             max_steps=self.max_steps)
        for t in task_transforms(self.model_cfg, task):  # a task-conditioned model: the task's task_index
            env.append_transform(t)
        return env


def make_env_factory(cfg, model):
    """The env factory for ``env.kind``, refusing envs whose action size differs from the checkpoint's."""
    return check_action_dim(_env_factory(cfg, model), model, cfg.checkpoint)


def _env_factory(cfg, model):
    kind = cfg.env.kind
    if kind == "metaworld":
        return MetaWorldFactory(model.cfg, _camera(cfg.env.camera), cfg.env.max_steps)
    if kind == "libero":
        return LiberoFactory(model.cfg, cfg.env.get("max_steps"))  # null: the suite's limit
    return SO101Factory(model.cfg, cfg.env.max_steps)


def episodes(cfg, task_list):
    """The evaluation's :class:`~jopat_rl.evaluation.EpisodeSpec` list: LIBERO's protocol (each task's
    first ``eval.episodes`` fixed init states, the first ``eval.seeds``, the suite step limits), else
    ``eval.episodes`` per task and seed at ``env.max_steps``."""
    from jopat_rl.evaluation import episode_specs, libero_episode_specs

    if cfg.env.kind == "libero":
        return libero_episode_specs(task_list, init_states=int(cfg.eval.episodes), seed=int(cfg.eval.seeds[0]),
                                    max_steps=cfg.env.get("max_steps"))
    return episode_specs(task_list, list(cfg.eval.seeds), int(cfg.eval.episodes), int(cfg.env.max_steps))


def run_identity(cfg, model) -> str:
    """The identity of an evaluation in its episode log: the hash of the weights being evaluated (``model`` as
    loaded: a checkpoint file or a ``save_pretrained`` directory, EMA or not), its config, and every setting that
    changes an episode's outcome. A resumed run reuses only the episodes of the same identity."""
    import hashlib
    import json

    from omegaconf import OmegaConf

    from jopat_rl.hashing import module_sha256

    settings = {"weights": module_sha256(model), "config": model.cfg.to_dict(), "use_ema": bool(cfg.use_ema),
                "env": OmegaConf.to_container(cfg.env, resolve=True),
                "model": OmegaConf.to_container(cfg.get("model") or {}, resolve=True)}
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def tasks(cfg) -> list[str]:
    if cfg.env.kind != "libero" or cfg.env.tasks:
        return list(cfg.env.tasks)
    from jopat_rl.envs.libero import _suite

    return [f"{s}:{i}" for s in cfg.env.suites.values() for i in range(_suite(s).n_tasks)]



def evaluate_policy(cfg, policy, factory, task_list: list[str], model, run_dir):
    """The :class:`~jopat_rl.evaluation.EvalReport` of ``policy`` on ``task_list``: the parallel evaluator
    (``eval.num_workers`` simulator processes, every episode appended to ``run_dir/episodes.jsonl``, resumed on
    a rerun), or with ``eval.video`` the in-process collector path, which records videos of its envs."""
    from jopat_rl.evaluation import evaluate, libero_init_state, seed_episode

    if cfg.eval.video:
        max_steps = cfg.env.get("max_steps") or 200
        return evaluate(policy, factory, episodes=cfg.eval.episodes, seeds=list(cfg.eval.seeds), tasks=task_list,
                        num_envs=cfg.eval.num_envs, parallel=False, progress=True,
                        frames_per_batch=int(max_steps), video_dir=run_dir / "videos")
    return evaluate(policy, factory, episodes(cfg, task_list), num_workers=int(cfg.eval.num_workers),
                    begin_episode=libero_init_state if cfg.env.kind == "libero" else seed_episode,
                    results_path=run_dir / "episodes.jsonl", run_id=run_identity(cfg, model), progress=True)

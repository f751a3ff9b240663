"""``make_*`` builders and the config check of the evaluation recipe."""

from __future__ import annotations

from pathlib import Path

from recipes.common import checks
from recipes.common.recipe_config import Checker


def _file_or_dir(cfg, key: str) -> str:
    """A save_pretrained directory is checked as a folder, anything else as a file."""
    from omegaconf import OmegaConf

    v = OmegaConf.select(cfg, key, default=None, throw_on_missing=False)
    return "dir" if v and Path(str(v)).expanduser().is_dir() else "file"


def validate(cfg) -> None:
    c = Checker(cfg, "recipes/evaluate/config.yaml")
    checks.check_common(c)
    c.path("checkpoint", _file_or_dir(cfg, "checkpoint"),
           " (model_ema/ or model_ema.pt from a pretrain/finetune run, or checkpoints/ckpt_*.pt)")
    kind = c.choice("env.kind", ("metaworld", "libero", "so101"))
    if kind == "metaworld":
        c.metaworld_tasks("env.tasks", allow_empty=False)
        from jopat_rl.envs.metaworld import METAWORLD_CAMERAS

        c.choice("env.camera", METAWORLD_CAMERAS)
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
    if c.get("model.action_dim", None) is not None:
        c.integer("model.action_dim", 1)
    c.raise_if_any()


def make_model(cfg):
    """The checkpoint's model on the recipe's ``device``; a user-given ``model.action_dim`` that differs from the
    checkpoint's is refused, and a missing pretrained weight (the paper preset's SDXL VAE / ResNet-18) is named
    before any env work."""
    from jopat_rl.training import load_world_model
    from jopat_rl.weights import MissingWeightsError
    from recipes.common.recipe_config import RecipeConfigError
    from recipes.common.stages import stage_device

    # model.latent_encoder_path / model.encoder_weights (null: the paths the checkpoint recorded)
    paths = {k: (cfg.get("model") or {}).get(k, None) for k in ("latent_encoder_path", "encoder_weights")}
    try:  # the model checks its pretrained weights before loading any (jopat_rl.weights.check_weights)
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
    from recipes.common.recipe_config import RecipeConfigError

    def checked(**kwargs):
        env = factory(**kwargs)
        found = int(env.action_spec.shape[-1])
        if found != model.cfg.action_dim:
            env.close()
            raise RecipeConfigError(f"model.action_dim: the checkpoint {checkpoint} has action_dim="
                                    f"{model.cfg.action_dim}, but the env ({kwargs}) takes {found}-d actions")
        return env

    return checked


def make_env_factory(cfg, model):
    """The env factory for ``env.kind``, refusing envs whose action size differs from the checkpoint's."""
    return check_action_dim(_env_factory(cfg, model), model, cfg.checkpoint)


def _env_factory(cfg, model):
    from torchrl.envs import InitTracker

    from recipes.common import builders

    kind = cfg.env.kind
    if kind == "metaworld":
        return builders.make_eval_env_factory(model.cfg, cfg.env.camera, cfg.env.max_steps)
    if kind == "libero":
        from jopat_rl.envs.libero import make_libero_env

        def libero(task, seed):
            # one multi-task model for every task of the suites: a task-conditioned model gets this task's
            # task_index from the env (its instruction's index in model.cfg.task_names)
            suite, task_id = task.rsplit(":", 1)
            env = make_libero_env(suite, int(task_id), image_size=model.cfg.image_size,
                                  max_steps=cfg.env.get("max_steps"), config=model.cfg)  # null: the suite's limit
            if "is_init" not in env.observation_spec.keys():
                env.append_transform(InitTracker())
            return env

        return libero
    from jopat_rl.envs.so101 import make_so101_env

    def so101(task, seed):
        from jopat_rl.transforms import task_transforms

        env = make_so101_env(task, seed=seed, image_size=model.cfg.image_size, frame_history=2,
                             max_steps=cfg.env.max_steps)
        for t in task_transforms(model.cfg, task):  # a task-conditioned model: the task's task_index
            env.append_transform(t)
        return env

    return so101


def tasks(cfg) -> list[str]:
    if cfg.env.kind != "libero" or cfg.env.tasks:
        return list(cfg.env.tasks)
    from jopat_rl.envs.libero import _suite

    return [f"{s}:{i}" for s in cfg.env.suites.values() for i in range(_suite(s).n_tasks)]


def make_run_dir(cfg) -> Path:
    p = Path(cfg.run_dir)
    p.mkdir(parents=True, exist_ok=True)
    return p

"""Every recipe rejects a wrong or missing config value or data path with a clear message,
before any simulator rollout or training step."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from recipes.common import builders  # noqa: E402
from recipes.common.recipe_config import RecipeConfigError  # noqa: E402

_make_folder_data = builders.make_folder_data  # the fixture below replaces it for the recipe-level tests


def _cfg(recipe, overrides, name="config"):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / recipe), version_base=None):
        return compose(config_name=name, overrides=overrides)


def _main(recipe):
    import importlib

    return importlib.import_module(f"recipes.{recipe}.main")


@pytest.fixture(autouse=True)
def no_long_work(monkeypatch):
    def fail(*a, **k):
        raise AssertionError("long work started before the config was checked")

    monkeypatch.setattr(builders, "make_metaworld_data", fail)
    monkeypatch.setattr(builders, "make_folder_data", fail)
    monkeypatch.setattr(builders, "load_world_model", fail, raising=False)


CASES = [
    ("quickstart", ["data.task=not-a-task-v3"], "data.task: unknown Meta-World task"),
    ("quickstart", ["pretrain.steps=-5"], "pretrain.steps: expected an integer >= 1, got -5"),
    ("quickstart", ["finetune.schedule=linear"], "finetune.schedule: expected one of ['constant', 'cosine']"),
    ("quickstart", ["eval.seeds=[0]"], "must be held out"),
    ("quickstart", ["model.variant=bogus"], "model.variant: expected one of"),
    ("quickstart", ["+model.depth=0.5"], "model.depth: expected an integer, got 0.5"),
    ("quickstart", ["logger=tensorboard"], "needs the 'tensorboard' package"),
    ("quickstart", ["data.camera=nope"], "data.camera: expected one of"),
    ("quickstart", ["data.video_tasks=[]"], "data.video_tasks: pretraining needs at least one"),
    ("quickstart", ["finetune.demo_fraction=0"], "finetune.demo_fraction: expected a number > 0.0"),
    ("quickstart", ["pretrain.precision=fp16"], "pretrain.precision: expected one of ['fp32', 'bf16', 'auto']"),
    ("quickstart", ["finetune.adamw_impl=apex"], "finetune.adamw_impl: expected one of ['fused', 'foreach'"),
    ("pretrain", ["pretrain.compile=maybe"], "pretrain.compile: expected true or false, got 'maybe'"),
    ("pretrain", ["data.kind=video_folder", "+data.folder=/no/such/videos", "+data.fps=10"],
     "data.folder: '/no/such/videos' does not exist or is not a directory"),
    ("pretrain", ["data.kind=lerobot", "+data.repo_id=x/y", "+data.root=/no/such/dataset"],
     "data.root: '/no/such/dataset' does not exist"),
    ("finetune", ["data.kind=libero_hdf5"], "data.files: missing; data.kind=libero_hdf5 needs it: pass +data.files="),
    ("finetune", ["data.kind=libero_hdf5", "+data.files=/no/such/suite"], "data.files: '/no/such/suite' does not exist"),
    ("finetune", ["data.kind=libero_hdf5", "+data.files=/tmp", "+data.state=yes"],
     "data.state: expected true or false, got 'yes'"),
    ("pretrain", ["ddp.backend=mpi"], "ddp.backend: expected one of"),
    ("finetune", ["init_from=/no/such/ckpt.pt"], "init_from: '/no/such/ckpt.pt' does not exist"),
    ("finetune", ["finetune.demo_fraction=0.5"], "mixes in action-free video"),
    ("finetune", ["data.num_demos=0"], "data.num_demos: expected an integer >= 1"),
    ("evaluate", [], "checkpoint: is required (???)"),
    ("evaluate", ["checkpoint=/no/such.pt"], "checkpoint: '/no/such.pt' does not exist"),
    ("evaluate", ["checkpoint=/no/such.pt", "env.kind=gym"], "env.kind: expected one of"),
    ("ablate", ["arms.joint.variant=bogus"], "arms.joint.variant: expected one of"),
    ("ablate", ["reference_arm=warm"], "reference_arm: 'warm' is not one of the arms"),
    ("ablate", ["eval.layout_seed=0"], "must be held out"),
    ("ablate", ["select=[joint,warm]"], "select: ['warm'] are not arms"),
]


@pytest.mark.parametrize("recipe,overrides,message", CASES)
def test_recipe_rejects_bad_config(recipe, overrides, message):
    cfg = _cfg(recipe, overrides)
    t0 = time.perf_counter()
    with pytest.raises(RecipeConfigError) as err:
        _main(recipe).run(cfg)
    assert message in str(err.value), str(err.value)
    assert str(err.value).startswith(f"config error in recipes/{recipe}/config.yaml")
    assert time.perf_counter() - t0 < 20


def test_paper_configs_name_their_missing_paths():
    cfg = _cfg("pretrain", [], name="paper_libero90")
    with pytest.raises(RecipeConfigError) as err:
        _main("pretrain").run(cfg)
    assert "data.root: is required (???)" in str(err.value)
    assert cfg.pretrain.steps == 100000 and cfg.pretrain.lr == 1e-4 and cfg.pretrain.schedule == "constant"
    ft = _cfg("finetune", [], name="paper_libero")
    assert ft.finetune.steps == 10000 and ft.finetune.schedule == "cosine" and ft.finetune.warmup_steps == 1000


def test_cli_prints_the_error_and_exits_2(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    p = subprocess.run([sys.executable, "-m", "recipes.finetune.main", "init_from=/no/such/ckpt.pt",
                        "finetune.steps=0", f"run_dir={tmp_path}/r"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2, p.stderr[-2000:]
    assert "config error in recipes/finetune/config.yaml" in p.stderr
    assert "init_from: '/no/such/ckpt.pt' does not exist" in p.stderr
    assert "finetune.steps: expected an integer >= 1, got 0" in p.stderr
    assert "Traceback" not in p.stderr


def test_unknown_key_is_refused_by_hydra():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="finetune.stepz"):
        _cfg("finetune", ["finetune.stepz=3"])


def test_paper_configs_use_the_train_config_paper_presets():
    """The paper yamls' optimisation is TrainConfig.paper_* (one source of the paper's values; global batches)."""
    from jopat_rl.training import TrainConfig
    from recipes.common.checks import train_config

    fields = ("lr", "weight_decay", "betas", "schedule", "warmup_steps", "batch_size", "grad_accumulation")
    for recipe, name, stage, preset in (("pretrain", "paper_libero90", "pretrain", TrainConfig.paper_pretrain),
                                        ("pretrain", "paper_droid_so101", "pretrain", TrainConfig.paper_pretrain),
                                        ("finetune", "paper_libero", "finetune", TrainConfig.paper_finetune)):
        tc, paper = train_config(_cfg(recipe, [], name=name)[stage], 0), preset()
        assert {f: getattr(tc, f) for f in fields} == {f: getattr(paper, f) for f in fields}, name


def test_stage_batch_size_reaches_the_train_config():
    from recipes.common.checks import train_config

    cfg = _cfg("quickstart", ["pretrain.batch_size=8", "finetune.batch_size=12"])
    assert train_config(cfg.pretrain, 0).batch_size == 8 and train_config(cfg.finetune, 0).batch_size == 12


# ------------------------------------------------------------------ model.action_dim: from the data
def _data(action_dim):
    return builders.TrainData(None, None, torch.zeros(10, action_dim), None, {})


def test_action_dim_is_taken_from_the_data_unless_given():
    from recipes.common import stages

    cfg = _cfg("finetune", [])
    assert cfg.model.action_dim is None
    assert stages.model_config(cfg, _data(6)).action_dim == 6  # null: from the demo actions
    assert stages.model_config(cfg, _data(4), preset="paper_architecture").action_dim == 4  # the paper preset's 7 does not win
    assert stages.model_config(_cfg("finetune", ["model.action_dim=6"]), _data(6)).action_dim == 6
    with pytest.raises(RecipeConfigError, match=r"model.action_dim=7, but the data \(data.kind=metaworld\) has "
                                                r"4-d actions"):
        stages.model_config(_cfg("finetune", ["model.action_dim=7"]), _data(4))


def test_action_dim_of_action_free_windows_comes_from_the_source(tmp_path):
    """Action-free windows keep the source's action width (their zero ``action_chunk``), and the data says it."""
    from tensordict import TensorDict

    from jopat_rl import JOPATConfig
    from jopat_rl.data.builder import DataPart, make_train_data
    from jopat_rl.data.sources import EpisodeListSource
    from jopat_rl.data.windows import WindowSpec
    from recipes.common import stages

    ep = TensorDict({"pixels": torch.randint(0, 255, (8, 3, 32, 32), dtype=torch.uint8),
                     "action": torch.zeros(8, 5)}, [8])
    data = make_train_data([DataPart(EpisodeListSource([ep]), tmp_path / "tracks", action_free=True)],
                           WindowSpec.from_config(JOPATConfig.tiny()), grid_size=5, work_dir=tmp_path, batch_size=2,
                           progress=False)
    assert data.demo is None and data.demo_actions is None and data.action_dim == 5
    assert data.video.sample()["action_chunk"].shape[-1] == 5
    assert stages.resolve_action_dim(_cfg("finetune", []), data)[0] == 5


def test_video_folder_needs_model_action_dim_and_lerobot_must_match_it(tmp_path):
    from test_sources import _make_lerobot

    from jopat_rl import JOPATConfig

    d = {"folder": str(tmp_path / "videos"), "fps": 10}
    with pytest.raises(RecipeConfigError, match="model.action_dim: data.kind=video_folder holds no actions"):
        _make_folder_data("video_folder", d, JOPATConfig.tiny(), tmp_path, 2, action_free=True)
    _make_lerobot(tmp_path / "lerobot", n_eps=1, T=12, size=32)  # 4-d actions
    d = {"repo_id": "local/jopat_test", "root": str(tmp_path / "lerobot")}
    with pytest.raises(RecipeConfigError, match=r"model.action_dim=7, but the LeRobot dataset local/jopat_test has "
                                                r"4-d actions"):
        _make_folder_data("lerobot", d, JOPATConfig.tiny(), tmp_path, 2, action_free=False, action_dim=7)


@pytest.fixture()
def tiny_checkpoint(tmp_path):
    from jopat_rl import JOPATConfig
    from jopat_rl.modules import JOPATWorldModel

    path = tmp_path / "model_ema.pt"
    JOPATWorldModel(JOPATConfig.tiny(depth=1, action_dim=7)).save(path)
    return path


def test_init_from_with_another_action_dim_is_refused(tiny_checkpoint, tmp_path):
    from jopat_rl import JOPATConfig

    with pytest.raises(RecipeConfigError, match=rf"model.action_dim: the checkpoint init_from={tiny_checkpoint} has "
                                                r"action_dim=7, but model.action_dim gives 4"):
        builders.make_model(JOPATConfig.tiny(depth=1), init_from=tiny_checkpoint)
    # through the finetune recipe: the synthetic demos are 4-d (the tiny preset's), the checkpoint 7-d
    cfg = _cfg("finetune", ["data.kind=synthetic", "data.num_samples=4", "+model.depth=1",
                            f"init_from={tiny_checkpoint}", f"run_dir={tmp_path}/run", "finetune.batch_size=2",
                            "eval.episodes=0", "logger=none"])
    with pytest.raises(RecipeConfigError, match=r"has action_dim=7, but the data \(data.kind=synthetic, 4-d actions\) "
                                                r"gives 4"):
        _main("finetune").run(cfg)


def test_evaluate_refuses_a_checkpoint_with_another_action_dim(tiny_checkpoint, tmp_path):
    cfg = _cfg("evaluate", [f"checkpoint={tiny_checkpoint}", "model.action_dim=4", f"run_dir={tmp_path}/ev"])
    with pytest.raises(RecipeConfigError, match=rf"model.action_dim: the checkpoint {tiny_checkpoint} has "
                                                r"action_dim=7, but model.action_dim=4 was given"):
        _main("evaluate").run(cfg)
    from recipes.evaluate import utils

    class Env:  # the env's action size is the data an evaluation runs on
        action_spec = torch.zeros(4)
        closed = False

        def close(self):
            self.closed = True

    env = Env()
    model = utils.make_model(_cfg("evaluate", [f"checkpoint={tiny_checkpoint}"]))
    factory = utils.check_action_dim(lambda **kw: env, model, tiny_checkpoint)
    with pytest.raises(RecipeConfigError, match=r"has action_dim=7, but the env .* takes 4-d actions"):
        factory(task="button-press-topdown-v3", seed=100)
    assert env.closed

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

from recipes.common import builders  # noqa: E402
from recipes.common.recipe_config import RecipeConfigError  # noqa: E402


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
    ("pretrain", ["data.kind=video_folder", "+data.folder=/no/such/videos", "+data.fps=10"],
     "data.folder: '/no/such/videos' does not exist or is not a directory"),
    ("pretrain", ["data.kind=lerobot", "+data.repo_id=x/y", "+data.root=/no/such/dataset"],
     "data.root: '/no/such/dataset' does not exist"),
    ("pretrain", ["ddp.backend=mpi"], "ddp.backend: expected one of"),
    ("finetune", ["init_from=/no/such/ckpt.pt"], "init_from: '/no/such/ckpt.pt' does not exist"),
    ("finetune", ["finetune.demo_fraction=0.5"], "mixes in action-free video"),
    ("finetune", ["data.num_demos=0"], "data.num_demos: expected an integer >= 1"),
    ("evaluate", [], "checkpoint: is required (???)"),
    ("evaluate", ["checkpoint=/no/such.pt"], "checkpoint: '/no/such.pt' does not exist"),
    ("evaluate", ["checkpoint=/no/such.pt", "env.kind=gym"], "env.kind: expected one of"),
    ("ablate", ["variants=[joint,bogus]"], "variants: expected a non-empty list"),
    ("ablate", ["arms=[warm]"], "arms: expected a non-empty list"),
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

"""Every recipe config, composed from the shared groups of ``recipes/conf`` through Hydra ``defaults``,
resolves to exactly the config the recipe had when each file carried its own copy of the blocks.

``tests/fixtures/recipe_configs_before.json`` holds those compositions (``OmegaConf.to_container(cfg,
resolve=True)``), produced by the code before the YAML was regrouped; it also holds a few compositions with
the command-line overrides the docs use, so the override paths are checked too.
"""

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
BEFORE = json.loads((ROOT / "tests" / "fixtures" / "recipe_configs_before.json").read_text())
HYDRA_CASES = [c for c in BEFORE["cases"] if c["recipe"] != "ood_eval"]


def _compose(recipe: str, name: str, overrides: list[str]) -> dict:
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / recipe), version_base=None):
        return OmegaConf.to_container(compose(config_name=name, overrides=overrides), resolve=True)


@pytest.mark.parametrize("case", HYDRA_CASES, ids=lambda c: f"{c['recipe']}-{c['config_name']}-{len(c['overrides'])}")
def test_recipe_config_resolves_as_before(case):
    assert _compose(case["recipe"], case["config_name"], case["overrides"]) == case["resolved"]


def test_every_recipe_config_is_covered():
    """A new recipe config file gets a fixture entry (the fixture is regenerated only by the code it pins)."""
    covered = {(c["recipe"], c["config_name"]) for c in BEFORE["cases"]}
    found = {(p.parent.name, p.stem) for p in (ROOT / "recipes").glob("*/*.yaml") if p.parent.name != "conf"}
    assert found == covered


def test_the_shared_blocks_are_not_copied():
    """The stage blocks live once, in recipes/conf: no recipe config spells out a full optimiser block."""
    for p in (ROOT / "recipes").glob("*/*.yaml"):
        if p.parent.name == "conf":
            continue
        text = p.read_text()
        assert not ("weight_decay:" in text and "adamw_impl:" in text), p
        assert "output_subdir" not in text, p  # the hydra block: recipes/conf/common.yaml


@pytest.mark.parametrize("recipe", ["pretrain", "finetune", "quickstart", "evaluate", "ablate", "ood_eval"])
def test_every_recipe_writes_into_its_run_dir(recipe):
    """The hydra block of recipes/conf/common.yaml reaches every recipe: outputs in run_dir, no chdir."""
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / recipe), version_base=None):
        cfg = compose(config_name="config", overrides=["run_dir=/tmp/somewhere"], return_hydra_config=True)
    assert cfg.hydra.run.dir == "/tmp/somewhere"
    assert cfg.hydra.output_subdir == ".hydra" and cfg.hydra.job.chdir is False


def test_ood_eval_config_is_the_argparse_one_plus_run_dir_and_select():
    before = next(c for c in BEFORE["cases"] if c["recipe"] == "ood_eval")["resolved"]
    now = _compose("ood_eval", "config", [])
    assert now.pop("run_dir") == "runs/ood_eval" and now.pop("select") == []
    assert now == before


def test_ood_eval_hydra_overrides_give_the_argparse_recipe_run():
    """The overrides docs/recipes.md shows give the run the argparse recipe made of its flags."""
    from recipes.ood_eval.main import plan

    overrides = ["run_dir=runs/o", "tasks=[reach-v3,push-v3]", "episodes=5", "seeds=[100,101]", "max_steps=16",
                 "select=[clean,occluder,blur]", "++variants.blur=camera_jitter", "~policies",
                 "+policies={jopat:'runs/qs/finetune/ckpt_00000003.pt',expert:expert}"]
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "ood_eval"), version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    assert cfg.run_dir == "runs/o"
    before = next(c for c in BEFORE["cases"] if c["recipe"] == "ood_eval")["resolved"]
    expected = {**before, "tasks": ["reach-v3", "push-v3"], "episodes": 5, "seeds": [100, 101], "max_steps": 16,
                "variants": {"clean": "none", "occluder": "occluder", "blur": "camera_jitter"},
                "policies": {"jopat": "runs/qs/finetune/ckpt_00000003.pt", "expert": "expert"}}
    assert plan(cfg) == expected and list(plan(cfg)["variants"]) == ["clean", "occluder", "blur"]

"""The quickstart pipeline end to end on its --smoke config, then the evaluate recipe on its output."""

import json
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg(recipe, overrides, name="smoke"):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / recipe), version_base=None):
        return compose(config_name=name, overrides=overrides)


@pytest.fixture(scope="module")
def quickstart_run(tmp_path_factory):
    from recipes.quickstart import main

    tmp = tmp_path_factory.mktemp("qs")
    cfg = _cfg("quickstart", [f"run_dir={tmp}/run", f"work_dir={tmp}/cache"])
    metrics = main.run(cfg)
    return tmp, metrics


def test_quickstart_smoke_writes_the_report(quickstart_run, capsys):
    tmp, metrics = quickstart_run
    run = tmp / "run"
    for name in ("metrics.json", "loss_curves.png", "success_table.md", "tracks_heldout.png", "track_error.png",
                 "rollout.mp4"):
        assert (run / name).is_file() and (run / name).stat().st_size > 0, name
    m = json.loads((run / "metrics.json").read_text())
    assert set(m["results"]) == {"JOPAT (tiny, EMA)", "scripted expert", "random"}
    for r in m["results"].values():
        assert 0.0 <= r["ci95"][0] <= r["success_rate"] <= r["ci95"][1] <= 1.0
    assert m["train"]["pretrain"]["steps"] == 3 and m["train"]["finetune"]["steps"] == 3
    assert (run / "pretrain" / "checkpoints" / "ckpt_00000003.pt").is_file()
    assert (run / "logs" / "quickstart" / "scalars" / "finetune" / "loss.csv").is_file()  # torchrl CSV logger
    assert "95% Wilson CI" in (run / "success_table.md").read_text()
    # sampled-track metrics of the EMA model: anchors 0, 4, ..., 28 of the 30-step held-out episode
    tm = m["track_metrics"]
    assert (tm["windows"], tm["horizon"], tm["points"], tm["seeds"], tm["every"]) == (8, 19, 100, [100], 4)
    assert tm["thresholds_px"] == [0.25, 0.5, 1.0, 2.0, 4.0] and tm["visibility"]
    for score in (tm["model"], tm["no_motion"]):
        assert len(score["error_px_per_step"]) == 19 and score["error_px"] >= 0
        for key in ("average_position_accuracy", "occlusion_accuracy", "average_jaccard"):
            assert 0.0 <= score[key] <= 1.0, key
    assert tm["no_motion"]["error_px"] < 5.0  # the expert barely moves in 19 steps: the trivial guess is close
    assert m["files"]["track_error"].endswith("track_error.png")
    assert "no-motion reference" in (run / "success_table.md").read_text()
    # pretraining saw only action-free samples
    hist = json.loads((run / "pretrain" / "pretrain_history.json").read_text())
    assert all(h["action_free_fraction"] == 1.0 for h in hist)
    ft = json.loads((run / "finetune" / "finetune_history.json").read_text())
    assert all(h["action_free_fraction"] == 0.0 for h in ft)


def test_evaluate_recipe_on_the_quickstart_checkpoint(quickstart_run):
    from recipes.evaluate import main

    tmp, _ = quickstart_run
    ckpt = sorted((tmp / "run" / "finetune" / "checkpoints").glob("ckpt_*.pt"))[-1]
    cfg = _cfg("evaluate", [f"checkpoint={ckpt}", f"run_dir={tmp}/eval", "eval.baselines=false"])
    out = main.run(cfg)
    assert "JOPAT button-press-topdown-v3" in out["results"]
    assert "| Task | SR (%)" in (tmp / "eval" / "success_table.md").read_text()


def test_ood_eval_recipe_on_the_quickstart_training_checkpoint(quickstart_run):
    from recipes.ood_eval import main

    tmp, _ = quickstart_run
    ckpt = sorted((tmp / "run" / "finetune" / "checkpoints").glob("ckpt_*.pt"))[-1]
    out = tmp / "ood"
    overrides = [f"run_dir={out}", "tasks=[button-press-topdown-v3]", "episodes=1", "max_steps=16",
                 "select=[clean,occluder,camera_jitter]", "~policies", f"+policies={{jopat:'{ckpt}',expert:expert}}"]
    results = main.run(_cfg("ood_eval", overrides, name="config"))
    assert set(results) == {"jopat", "expert"}
    for policy in results.values():
        assert set(policy) == {"clean", "occluder", "camera_jitter"}
        for cell in policy.values():
            assert cell["button-press-topdown-v3"]["episodes"] == 1
    table = (out / "table.md").read_text()
    assert "| Task | clean | occluder | camera_jitter |" in table and "| Avg. |" in table
    assert "### Variant `occluder`" in table and "| Task | jopat | expert |" in table
    assert (out / "results.json").is_file() and "occluder" in (out / "config.yaml").read_text()


@pytest.mark.slow
def test_ablate_smoke(tmp_path):
    from recipes.ablate import main

    cfg = _cfg("ablate", [f"run_dir={tmp_path}/run", f"work_dir={tmp_path}/cache"])
    out = main.run(cfg)
    assert set(out["arms"]) == {"joint", "action_only", "joint_pretrained"}
    assert set(out["baselines"]) == {"expert", "random"} and set(out["differences"]) == {"action_only",
                                                                                          "joint_pretrained"}
    assert out["track_metrics"]["action_only"] is None and out["track_metrics"]["joint"]["windows"] > 0
    table = (tmp_path / "run" / "table.md").read_text()
    assert "## Sampled tracks" in table and "| action_only | no tracks |" in table
    assert "| Task | joint | action_only | joint_pretrained | expert | random |" in table and "Average SR" in table
    # resumable: a second run finds every episode on disk and plays none
    episodes = tmp_path / "run" / "joint" / "seed0" / "episodes" / "reach-v3.json"
    before = episodes.stat().st_mtime_ns
    wall = json.loads((tmp_path / "run" / "joint" / "seed0" / "wall_time.json").read_text())
    assert len(wall["runs"]) == 1 and wall["runs"][0]["finished"] and wall["seconds"] > 0
    assert wall["runs"][0]["commit"] and wall["runs"][0]["machine"]
    assert out["job_wall_time_s"]["joint"][0] == wall["seconds"]
    main.run(cfg)
    assert episodes.stat().st_mtime_ns == before
    # the pass over the finished job is not counted as more time on it
    assert json.loads((tmp_path / "run" / "joint" / "seed0" / "wall_time.json").read_text()) == wall


@pytest.mark.slow
def test_pretrain_then_finetune_recipes(tmp_path):
    from recipes.finetune import main as ft
    from recipes.pretrain import main as pt

    out = pt.run(_cfg("pretrain", [f"run_dir={tmp_path}/pre", f"work_dir={tmp_path}/cache"]))
    assert Path(out["model_ema"]).is_file()
    assert sorted(p.name for p in Path(out["model_ema_dir"]).iterdir()) == ["config.json", "model.safetensors"]
    res = ft.run(_cfg("finetune", [f"run_dir={tmp_path}/ft", f"work_dir={tmp_path}/cache",
                                   f"init_from={out['model_ema_dir']}"]))  # the safetensors directory
    assert res["init_from"] == out["model_ema_dir"] and "results" in res
    assert res["track_metrics"]["windows"] == 8 and "average_jaccard" in res["track_metrics"]["model"]

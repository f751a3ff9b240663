"""Reliability of the LeRobot routes (issue 25): the plugin refuses frames LeRobot never gives and
missing local model folders; the plugin and the recipe build the same model from the same dataset."""
import os
import time

import pytest
import torch

pytest.importorskip("lerobot")

CAM, WRIST = "observation.images.front", "observation.images.wrist"
OVERRIDES = {"depth": 1, "executed_prefix": 4}


def _plugin():
    from lerobot.configs.parser import load_plugin

    load_plugin("jopat_rl.lerobot")


def _hand_policy():
    """A policy over one 32x32 camera and a 4-d action, built from features alone."""
    _plugin()
    from lerobot.configs.types import FeatureType, PolicyFeature

    from jopat_rl.lerobot.configuration_jopat import JOPATLeRobotConfig
    from jopat_rl.lerobot.modeling_jopat import JOPATLeRobotPolicy

    cfg = JOPATLeRobotConfig(device="cpu", overrides=dict(OVERRIDES),
                             input_features={CAM: PolicyFeature(FeatureType.VISUAL, (3, 32, 32))},
                             output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    return JOPATLeRobotPolicy(cfg)


BAD_FRAMES = {
    "float [0, 255]": (lambda: torch.rand(1, 3, 32, 32) * 255, r"found values in \[0"),
    "float [-1, 1]": (lambda: torch.rand(1, 3, 32, 32) * 2 - 1, r"found values in \[-"),
    "NaN": (lambda: torch.full((1, 3, 32, 32), float("nan")), "NaN or inf"),
    "uint16": (lambda: torch.zeros(1, 3, 32, 32, dtype=torch.uint16), "found dtype torch.uint16"),
}


@pytest.mark.parametrize("case", sorted(BAD_FRAMES))
def test_plugin_refuses_frames_lerobot_never_gives(case):
    policy = _hand_policy()
    make, found = BAD_FRAMES[case]
    with pytest.raises(ValueError, match=rf"camera '{CAM}': expected (uint8 or )?float frames in \[0, 1\].*{found}"):
        policy.select_action({CAM: make()})


def test_plugin_accepts_what_lerobot_gives():
    """LeRobot's dataloader gives float32 frames in [0, 1] (video decoding and image to_tensor), sims uint8."""
    policy = _hand_policy()
    assert policy.select_action({CAM: torch.rand(1, 3, 32, 32)}).shape == (1, 4)
    policy.reset()
    assert policy.select_action({CAM: torch.randint(0, 256, (1, 3, 32, 32), dtype=torch.uint8)}).shape == (1, 4)


@pytest.mark.parametrize("name", ["/abs/missing/model", "runs/typo", "./runs/x", "runs/a/b/pretrained_model"])
def test_missing_local_model_folder_is_refused_at_once_offline(name):
    _plugin()
    from jopat_rl.lerobot.configuration_jopat import JOPATLeRobotConfig
    from jopat_rl.lerobot.modeling_jopat import JOPATLeRobotPolicy

    for loader in (JOPATLeRobotPolicy.from_pretrained, JOPATLeRobotConfig.from_pretrained):
        t0 = time.monotonic()
        with pytest.raises(FileNotFoundError, match=rf"'{name}': expected a local model folder.*found no such directory"):
            loader(name)
        assert time.monotonic() - t0 < 2.0  # no network retries
    assert not os.path.exists(name)


def test_both_lerobot_routes_build_the_same_model_config(tmp_path, one_thread, caplog):
    """Issue 25, point 4: on one two-camera, ten-task dataset with state, the recipe
    (``stages.make_data`` + ``stages.model_config``) and ``lerobot-train``'s ``make_policy`` (the
    plugin, from the dataset's features and metadata) build the same model: views, state, actions, tasks."""
    import logging

    from test_lerobot_real import LIBERO_TASKS, _cfg, _tiny_run, make_libero_layout_dataset

    from recipes.common import stages

    root, repo = tmp_path / "libero", "local/libero_goal_lerobot"
    make_libero_layout_dataset(root, per_task=1)
    cams = ["observation.images.image", "observation.images.wrist_image"]
    cfg = _cfg(["data.kind=lerobot", f"+data.repo_id={repo}", f"+data.root={root}",
                f"+data.camera_key=[{','.join(cams)}]", "+data.state_key=observation.state",
                "+model.num_views=2", "+model.state_dim=8"] + _tiny_run(tmp_path))
    data = stages.make_data(cfg, demos=True, videos=False, batch_size=4, progress=False)
    recipe = stages.model_config(cfg, data)

    _plugin()
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config

    with caplog.at_level(logging.INFO):
        policy = make_policy(make_policy_config("jopat", device="cpu", overrides={"depth": 1}),
                             ds_meta=LeRobotDatasetMetadata(repo, root=root))
    plugin = policy.jopat_cfg
    assert policy.config.cameras == cams
    fields = ("num_views", "state_dim", "action_dim", "task_conditioning", "task_names")
    assert {f: getattr(plugin, f) for f in fields} == {f: getattr(recipe, f) for f in fields}
    assert (plugin.num_views, plugin.state_dim, plugin.action_dim, plugin.task_conditioning) == (2, 8, 7, "embedding")
    assert sorted(plugin.task_names) == sorted(LIBERO_TASKS)
    assert "follows the dataset" in caplog.text and "state_dim 8" in caplog.text and "over 10 task(s)" in caplog.text
    # the choices are in the saved config, so a reload builds the same model without the dataset
    policy.save_pretrained(tmp_path / "p")
    from jopat_rl.lerobot.modeling_jopat import JOPATLeRobotPolicy

    assert JOPATLeRobotPolicy.from_pretrained(tmp_path / "p").jopat_cfg == plugin


def test_lerobot_loads_only_the_frames_the_policy_reads(tmp_path):
    """``lerobot-train``'s ``make_dataset`` asks, per key, for the tracked camera's clip, the other camera's
    history and the current state, not a 21-frame clip of every ``observation.*`` key; an unused camera
    gets its current frame only. The JOPAT batch is the one the full clips gave."""
    from test_lerobot_real import make_libero_layout_dataset

    _plugin()
    from lerobot.datasets import factory
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config

    from jopat_rl.lerobot.modeling_jopat import lerobot_batch_to_jopat

    root, repo = tmp_path / "libero", "local/libero_goal_lerobot"
    make_libero_layout_dataset(root, per_task=1, T=6)
    meta = LeRobotDatasetMetadata(repo, root=root)
    img, wrist = "observation.images.image", "observation.images.wrist_image"
    cfg = make_policy_config("jopat", device="cpu", overrides={"depth": 1})
    asked = factory.resolve_delta_timestamps(cfg, meta)  # what make_dataset asks for, before make_policy
    n = len(cfg.observation_delta_indices)
    assert {k: len(v) for k, v in asked.items()} == {img: n, wrist: 2, "observation.state": 1, "action": 19}
    assert asked[wrist] == [-0.1, 0.0] and asked["observation.state"] == [0.0]
    one = make_policy_config("jopat", device="cpu", overrides={"depth": 1}, camera_keys=[wrist], use_state=False)
    assert set(factory.resolve_delta_timestamps(one, meta)) == {wrist, "action"}

    policy = make_policy(cfg, ds_meta=meta)
    full = {k: [i / meta.fps for i in cfg.observation_delta_indices] for k in (img, wrist, "observation.state")}
    full["action"] = asked["action"]
    rows = [0, 3, 8]
    batches = [torch.utils.data.default_collate([LeRobotDataset(repo, root=root, delta_timestamps=d)[i] for i in rows])
               for d in (asked, full)]
    tds = [lerobot_batch_to_jopat(b, policy.config, policy.tracker, policy._queries, policy.jopat_cfg) for b in batches]
    assert set(tds[0].keys()) == set(tds[1].keys())
    for k in tds[0].keys():
        torch.testing.assert_close(tds[0][k], tds[1][k], rtol=0, atol=0, msg=k)
    loss, _ = policy.forward(batches[0])
    assert torch.isfinite(loss)


def test_finetune_on_lerobot_data_says_why_evaluation_is_skipped_and_names_the_model_directory():
    from types import SimpleNamespace

    from omegaconf import OmegaConf

    from recipes.finetune import utils

    cfg = OmegaConf.create({"eval": {"episodes": 5}})
    reason = utils.eval_skipped(cfg, SimpleNamespace(info={"kind": "lerobot"}))
    assert reason.startswith("data.kind=lerobot: this recipe evaluates in Meta-World only")
    assert utils.eval_skipped(cfg, SimpleNamespace(info={"kind": "metaworld"})) is None
    assert utils.eval_skipped(OmegaConf.create({"eval": {"episodes": 0}}), SimpleNamespace(info={})) == "eval.episodes=0"
    lines = utils.training_lines({"steps": 2, "model_ema": "runs/x/model_ema.pt", "model_ema_dir": "runs/x/model_ema"},
                                 reason)
    assert lines[0] == f"evaluation skipped: {reason}" and lines[-1].endswith("model directory (from_pretrained): "
                                                                               "runs/x/model_ema")


def _lerobot_cfg(tmp_path, root, *extra):
    from test_lerobot_real import _cfg, _tiny_run

    return _cfg(["data.kind=lerobot", "+data.repo_id=local/libero_goal_lerobot", f"+data.root={root}",
                 "+data.state_key=observation.state", "+model.state_dim=8", *extra] + _tiny_run(tmp_path))


def test_recipe_data_errors_are_clean_config_errors(tmp_path):
    """A camera key the dataset lacks, an empty or partial data.root: RecipeConfigError (exit 2), never a
    traceback, and no download hint for a local dataset."""
    import shutil

    from test_lerobot_real import make_libero_layout_dataset

    from recipes.common import stages
    from recipes.common.recipe_config import RecipeConfigError

    root = tmp_path / "libero"
    make_libero_layout_dataset(root, per_task=1)
    cfg = _lerobot_cfg(tmp_path, root, "+data.camera_key=observation.images.nope")
    with pytest.raises(RecipeConfigError, match=r"data.camera_key .*'observation.images.nope'.* its cameras are"):
        stages.make_data(cfg, demos=True, videos=False, batch_size=2, progress=False)
    (tmp_path / "empty").mkdir()
    partial = tmp_path / "partial"
    shutil.copytree(root, partial)
    shutil.rmtree(partial / "data")
    for folder, lacks in ((tmp_path / "empty", "meta/info.json"), (partial, r"data/\*/\*.parquet")):
        cfg = _lerobot_cfg(tmp_path, folder, "+data.camera_key=observation.images.image")
        with pytest.raises(RecipeConfigError, match=rf"data.root: .*lacks \[.*'{lacks}'.*expected a complete LeRobot") as e:
            stages.make_data(cfg, demos=True, videos=False, batch_size=2, progress=False)
        assert "download" not in str(e.value)


def test_init_from_with_another_number_of_views_is_a_config_error(tmp_path):
    from jopat_rl import JOPATConfig
    from jopat_rl.modules import JOPATWorldModel
    from recipes.common import builders
    from recipes.common.recipe_config import RecipeConfigError

    JOPATWorldModel(JOPATConfig.tiny(depth=1, action_dim=4)).save(tmp_path / "m.pt")
    with pytest.raises(RecipeConfigError, match=r"init_from: .*num_views: checkpoint 1 vs model 2.*\+model.num_views"):
        builders.make_model(JOPATConfig.tiny(depth=1, action_dim=4, num_views=2), init_from=tmp_path / "m.pt")

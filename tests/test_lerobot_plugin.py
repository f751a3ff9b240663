"""The LeRobot policy plugin (``jopat_rl.lerobot``, issue 16 point 3).

Fast: the config registers with LeRobot and derives the project's ``JOPATConfig``; a batch that
LeRobot's own ``LeRobotDataset`` (with the plugin's ``delta_timestamps``) draws from a dataset
written with LeRobot's writer becomes a JOPAT batch whose actions, masks and tracks match what the
test wrote (a texture sliding one pixel per frame: the true track is ``query + (k + 1, 0)``), and
gives a finite loss; ``select_action`` replans every ``executed_prefix`` steps and executes the
sampled chunk's prefix, and the TorchRL ``JOPATActor`` on ``policy.model`` samples the same chunk;
LeRobot's ``save_pretrained`` / ``from_pretrained`` round-trips the actions.

Slow: ``lerobot-train`` (the module behind the console script) trains 2 steps offline with
``--policy.type=jopat --policy.discover_packages_path=jopat_rl.lerobot``; ``lerobot-eval`` runs the
checkpoint for 2 episodes on the SO-101 sim (``--env.type=so101``); LeRobot's ``record_loop`` drives
the sim-backed SO-101 robot with it and records a LeRobot dataset.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
CAM = "observation.images.front"
SIZE, T_EP, N_EP = 64, 24, 2
OVERRIDES = {"depth": 1, "executed_prefix": 4}


def _texture(size):
    import cv2

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (size, 3 * size, 3)).astype(np.float32), (0, 0), 2)
    return cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def frame_at(tex, t, size=SIZE):
    """The scene at step ``t``: the texture window moved ``t`` pixels right, so content moves 1 px/frame left."""
    return np.ascontiguousarray(tex[:, t:t + size])


def make_dataset(root, repo_id="local/jopat_so101"):
    """An SO-101-sim-like dataset with lerobot's writer: the ``front`` camera as images, the
    sim's 4-d ``[dx, dy, dz, grasp]`` action, a task string. Returns the actions written."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {CAM: {"dtype": "image", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channels"]},
             "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grasp"]}}
    ds = LeRobotDataset.create(repo_id, fps=10, features=feats, root=root, use_videos=False)
    tex = _texture(SIZE)
    actions = np.zeros((N_EP, T_EP, 4), np.float32)
    for e in range(N_EP):
        for t in range(T_EP):
            actions[e, t] = [np.sin(t / 3 + e), np.cos(t / 4), 0.5 - t / T_EP, float(t % 2)]
            ds.add_frame({CAM: frame_at(tex, t), "action": actions[e, t], "task": "pick the cube"})
        ds.save_episode()
    ds.finalize()
    return actions


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot_plugin") / "ds"
    return root, make_dataset(root)


def _plugin():
    from lerobot.configs.parser import load_plugin

    load_plugin("jopat_rl.lerobot")  # what --policy.discover_packages_path=jopat_rl.lerobot does


def _policy(root, **config):
    """LeRobot's own factory: make_policy with the dataset metadata (features and stats)."""
    _plugin()
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config

    meta = LeRobotDatasetMetadata("local/jopat_so101", root=root)
    cfg = make_policy_config("jopat", device="cpu", overrides=dict(OVERRIDES), **config)
    return make_policy(cfg, ds_meta=meta), meta


def test_config_registers_and_derives_the_project_config():
    _plugin()
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    from jopat_rl import JOPATConfig
    from jopat_rl.lerobot import configuration_jopat, modeling_jopat, processor_jopat

    assert PreTrainedConfig.get_choice_class("jopat") is configuration_jopat.JOPATLeRobotConfig
    assert get_policy_class("jopat") is modeling_jopat.JOPATLeRobotPolicy
    assert callable(processor_jopat.make_jopat_pre_post_processors)
    cfg = configuration_jopat.JOPATLeRobotConfig(device="cpu", overrides={"depth": 1, "future_offset": 8})
    assert cfg.jopat_config(action_dim=4) == JOPATConfig.tiny(depth=1, future_offset=8, action_dim=4)
    # frames t-1 .. t + max(H + 1, H_p) = t + 19; actions t .. t + K - 1
    assert cfg.observation_delta_indices == list(range(-1, 20))
    assert cfg.action_delta_indices == list(range(19))
    with pytest.raises(ValueError, match=r"\['dpeth'\] are not JOPATConfig fields"):
        configuration_jopat.JOPATLeRobotConfig(device="cpu", overrides={"dpeth": 1})
    with pytest.raises(ValueError, match=r"\['action_dim'\] come from the dataset"):
        configuration_jopat.JOPATLeRobotConfig(device="cpu", overrides={"action_dim": 3})
    with pytest.raises(ValueError, match="executed_prefix=30 must lie in"):
        configuration_jopat.JOPATLeRobotConfig(device="cpu", overrides={"executed_prefix": 30})


def test_importing_jopat_rl_does_not_import_lerobot():
    code = "import sys, jopat_rl, jopat_rl.lerobot; assert 'lerobot' not in sys.modules, 'lerobot imported'"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_forward_on_a_real_lerobot_batch(dataset):
    root, actions = dataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from jopat_rl import keys as K
    from jopat_rl.lerobot.modeling_jopat import lerobot_batch_to_jopat
    from jopat_rl.tracks.grid import query_grid

    policy, meta = _policy(root)
    # the normalisers hold the dataset's min/max, from LeRobot's stats
    assert torch.allclose(policy.model.action_norm.loc, torch.tensor((actions.max((0, 1)) + actions.min((0, 1))) / 2))
    ds = LeRobotDataset("local/jopat_so101", root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    rows = [3, T_EP - 6, T_EP + 2]  # episode 0 step 3 (complete), step 18 (runs past the end), episode 1 step 2
    batch = torch.utils.data.default_collate([ds[i] for i in rows])
    pre, _ = policy_processors(policy)
    batch = pre(batch)
    td = lerobot_batch_to_jopat(batch, policy.config, policy.tracker, query_grid(SIZE, SIZE, 10))
    # actions a_{t..t+K-1}, padded with the last one past the episode end
    for r, (e, t) in enumerate([(0, 3), (0, T_EP - 6), (1, 2)]):
        ref = actions[e, np.minimum(np.arange(t, t + 19), T_EP - 1)]
        torch.testing.assert_close(td[K.ACTION_CHUNK][r], torch.from_numpy(ref))
        assert td[K.ACTION_MASK][r].tolist() == [t + k <= T_EP - 1 for k in range(19)]
        assert td[K.TRACK_MASK][r].tolist() == [t + 1 + k <= T_EP - 1 for k in range(19)]
        assert bool(td[K.FUTURE_MASK][r]) == (t + 17 <= T_EP - 1)
    # history o_{t-1:t}: the frames written
    tex = _texture(SIZE)
    assert torch.equal(td[K.PIXELS_HISTORY][0, 0], torch.from_numpy(frame_at(tex, 2)).permute(2, 0, 1))
    assert torch.equal(td[K.FUTURE_PIXELS][0, 1], torch.from_numpy(frame_at(tex, 3 + 17)).permute(2, 0, 1))
    # Lucas-Kanade tracks of the sliding texture: each visible interior point moves 1 px left per frame
    q = query_grid(SIZE, SIZE, 10)
    truth = q[None] - torch.tensor([1.0, 0.0]) * torch.arange(1, 20)[:, None, None]
    inner = (q[:, 0] > 24) & (q[:, 0] < 40) & (q[:, 1] > 10) & (q[:, 1] < 54)  # never leaves the frame
    err = (td[K.TRACKS][0][:, inner] - truth[:, inner]).norm(dim=-1)
    assert td[K.VISIBILITY][0][:, inner].all() and err.max() < 0.5, err.max()
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and loss.requires_grad
    assert {"loss_action", "loss_latent", "loss_track", "loss_visibility"} <= set(info)
    loss.backward()
    assert policy.model.action_head.weight.grad is not None


def test_two_cameras_state_and_the_episode_end():
    """A hand-built batch in LeRobot's layout (two cameras, state, the last frame of an episode as anchor)."""
    _plugin()
    from lerobot.configs.types import FeatureType, PolicyFeature

    from jopat_rl import keys as K
    from jopat_rl.lerobot.configuration_jopat import JOPATLeRobotConfig
    from jopat_rl.lerobot.modeling_jopat import lerobot_batch_to_jopat
    from jopat_rl.tracks.grid import query_grid
    from jopat_rl.tracks.lucas_kanade import LucasKanadeTracker

    wrist = "observation.images.wrist"
    cfg = JOPATLeRobotConfig(device="cpu", overrides=dict(OVERRIDES), use_state=True, camera_keys=[wrist, CAM],
                      input_features={CAM: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                                      wrist: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                                      "observation.state": PolicyFeature(FeatureType.STATE, (6,))},
                      output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    cfg.validate_features()
    jc = cfg.jopat_config()
    assert (jc.num_views, jc.state_dim, jc.action_dim) == (2, 6, 4)
    n, b = len(cfg.observation_delta_indices), 2
    frames = {k: torch.rand(b, n, 3, 32, 32) for k in (CAM, wrist)}
    pad = torch.zeros(b, n, dtype=torch.bool)
    pad[1, 2:] = True  # row 1: o_t is its episode's last frame (clip index 1), everything after is padding
    batch = {**frames, f"{wrist}_is_pad": pad, f"{CAM}_is_pad": torch.zeros(b, n, dtype=torch.bool),
             "observation.state": torch.arange(b * n * 6, dtype=torch.float32).reshape(b, n, 6),
             "action": torch.rand(b, 19, 4), "action_is_pad": pad[:, 1:20]}
    td = lerobot_batch_to_jopat(batch, cfg, LucasKanadeTracker(), query_grid(64, 64, 10))
    hist = td[K.PIXELS_HISTORY]
    assert hist.shape == (b, 2, 2, 3, 64, 64) and hist.dtype == torch.uint8
    # view 0 = camera_keys[0], resized; the resize is torch's own (its rounding may differ by 1 between batch shapes)
    up = torch.nn.functional.interpolate(frames[wrist][:, 1] * 255, size=(64, 64), mode="bilinear", antialias=True)
    assert (hist[:, 1, 0].float() - up.round().clamp(0, 255)).abs().max() <= 1
    assert (hist[:, 1, 0].float() - up).abs().mean() < 0.3
    torch.testing.assert_close(td[K.STATE], batch["observation.state"][:, 1])  # the state at t
    assert not td[K.TRACK_MASK][1].any() and td[K.TRACK_MASK][0].all()  # tracked camera = wrist, its padding
    assert not td[K.FUTURE_MASK][1] and td[K.FUTURE_MASK][0] and not td[K.ACTION_MASK][1, 1:].any()
    with pytest.raises(ValueError, match=rf"key '{wrist}': expected a clip \[B, 21, 3, H, W\]"):
        lerobot_batch_to_jopat({**batch, wrist: frames[wrist][:, 0]}, cfg, LucasKanadeTracker(), query_grid(64, 64, 10))
    with pytest.raises(ValueError, match=r"policy.camera_keys \['observation.images.side'\] are not visual"):
        JOPATLeRobotConfig(device="cpu", camera_keys=["observation.images.side"], input_features=cfg.input_features,
                    output_features=cfg.output_features).validate_features()


def policy_processors(policy):
    from lerobot.policies.factory import make_pre_post_processors

    return make_pre_post_processors(policy.config, dataset_stats=None)


def _obs(seed=0, b=1, size=96):
    g = torch.Generator().manual_seed(seed)
    return {CAM: torch.rand(b, 3, size, size, generator=g), "task": ["pick the cube"] * b}


def test_select_action_replans_every_executed_prefix(dataset):
    root, _ = dataset
    policy, _ = _policy(root)
    policy.eval()
    obs = _obs(b=2)  # another resolution than the training frames: resized to image_size
    torch.manual_seed(7)
    chunk = policy.predict_action_chunk(obs)
    assert chunk.shape == (2, 19, 4) and policy.replans == 1
    policy.reset()
    torch.manual_seed(7)
    first = torch.stack([policy.select_action(obs) for _ in range(4)], 1)
    torch.testing.assert_close(first, chunk[:, :4])  # the prefix of the chunk, in order
    counts = [policy.replans]
    for _ in range(8):
        assert policy.select_action(obs).shape == (2, 4)
        counts.append(policy.replans)
    assert counts == [1, 2, 2, 2, 2, 3, 3, 3, 3]  # a new chunk at steps 4 and 8
    policy.reset()
    assert policy.replans == 0 and policy._carry is None
    # the TorchRL front door on the same module gives the same chunk for the same noise
    from tensordict import TensorDict

    from jopat_rl.modules import JOPATActor

    obs = _obs(size=SIZE)  # at image_size: no resize, so the uint8 frames are exact
    torch.manual_seed(5)
    chunk = policy.predict_action_chunk(obs)
    frame = (obs[CAM] * 255).round().to(torch.uint8)
    td = TensorDict({"pixels_history": torch.stack([frame, frame], 1)}, [1])  # o_0 repeated, as CatFrames does
    torch.manual_seed(5)
    torch.testing.assert_close(JOPATActor(policy.model)(td)["action_chunk"], chunk, rtol=0, atol=0)


def test_save_pretrained_round_trip(dataset, tmp_path):
    root, _ = dataset
    from jopat_rl.lerobot.modeling_jopat import JOPATLeRobotPolicy

    policy, _ = _policy(root)
    policy.eval()
    policy.save_pretrained(tmp_path / "p")
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["config.json", "model.safetensors"]
    assert json.loads((tmp_path / "p" / "config.json").read_text())["type"] == "jopat"
    loaded = JOPATLeRobotPolicy.from_pretrained(tmp_path / "p")
    assert loaded.jopat_cfg == policy.jopat_cfg
    outs = []
    for p in (policy, loaded):
        p.reset()
        torch.manual_seed(3)
        outs.append(torch.stack([p.select_action(_obs(s)) for s in range(5)]))
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)
    # weights that do not fit the config are refused whole, not half-loaded
    from safetensors.torch import load_file, save_file

    state = load_file(tmp_path / "p" / "model.safetensors")
    state.pop("model.action_head.bias")
    save_file(state, tmp_path / "p" / "model.safetensors")
    with pytest.raises(ValueError, match=r"missing \['action_head.bias'\]"):
        JOPATLeRobotPolicy.from_pretrained(tmp_path / "p")


# lerobot-eval with --env.type=so101 stops at the first episode end: the SO-101 sim reports info["succeed"], LeRobot
# reads "is_success"; --env.type=jopat_so101 (the plugin's config: the sim with is_success) runs to the end
EVAL_CLI_FAILURE = "KeyError: 'is_success'"


TRAIN_FLAGS = ["--policy.type=jopat", "--policy.discover_packages_path=jopat_rl.lerobot", "--policy.push_to_hub=false",
               "--steps=2", "--wandb.enable=false", "--eval_freq=0"]
EVAL_FLAGS = ["--env.discover_packages_path=jopat_rl.lerobot", "--env.type=jopat_so101", "--env.image_obs=true",
              "--eval.n_episodes=2"]


def test_docs_show_the_commands_the_slow_tests_run():
    doc = (ROOT / "docs" / "lerobot.md").read_text()
    for flag in [*TRAIN_FLAGS, *EVAL_FLAGS, "python -m lerobot.scripts.lerobot_train", "lerobot_eval",
                 EVAL_CLI_FAILURE, "make_so101_eval_env", "EEDeltaToJoints", "record_loop"]:
        assert flag in doc, f"docs/lerobot.md lacks {flag!r}"


def test_docstring_examples():
    import doctest

    from jopat_rl.lerobot import configuration_jopat

    assert doctest.testmod(configuration_jopat).failed == 0


# --- the LeRobot entry points -------------------------------------------------------------------
def _offline_env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
            "WANDB_MODE": "disabled", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _run(args, cwd):
    res = subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=_offline_env(), capture_output=True,
                         text=True, timeout=900)
    assert res.returncode == 0, f"{' '.join(args)} failed:\n{res.stdout[-3000:]}\n{res.stderr[-6000:]}"
    return res.stdout + res.stderr


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    """``lerobot-train`` with the plugin: 2 steps, offline, no hub, no wandb."""
    root, _ = dataset
    out = tmp_path_factory.mktemp("lerobot_train") / "run"
    log = _run(["lerobot.scripts.lerobot_train", *TRAIN_FLAGS, f"--policy.overrides={json.dumps(OVERRIDES)}",
                "--policy.device=cpu", "--dataset.repo_id=local/jopat_so101", f"--dataset.root={root}",
                "--batch_size=2", "--num_workers=0", "--log_freq=1", "--save_freq=2", f"--output_dir={out}"], cwd=ROOT)
    return out / "checkpoints" / "last" / "pretrained_model", log


@pytest.mark.slow
def test_lerobot_train_two_steps(trained):
    ckpt, log = trained
    assert "step:2" in log.replace(" ", "") or "step: 2" in log, log[-2000:]
    assert (ckpt / "model.safetensors").is_file() and json.loads((ckpt / "config.json").read_text())["type"] == "jopat"
    assert (ckpt / "policy_preprocessor.json").is_file()


@pytest.mark.slow
def test_lerobot_eval_on_the_so101_sim(trained, tmp_path):
    """``lerobot-eval`` (the CLI, --env.type=jopat_so101 through the plugin) scores 2 episodes; LeRobot's
    ``eval_policy`` Python API runs 2 more on the same env (docs/lerobot.md)."""
    ckpt, _ = trained
    out = tmp_path / "cli"
    _run(["lerobot.scripts.lerobot_eval", f"--policy.path={ckpt}", "--policy.device=cpu", *EVAL_FLAGS,
          "--env.episode_length=8", "--eval.batch_size=1", f"--output_dir={out}"], cwd=ROOT)
    cli = json.loads((out / "eval_info.json").read_text())
    assert cli["overall"]["n_episodes"] == 2, cli["overall"]
    (task,) = cli["per_task"]
    assert task["task_group"] == "jopat_so101" and len(task["metrics"]["successes"]) == 2, task
    _plugin()
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot_env_so101.configuration_so101 import SO101Env

    from jopat_rl.lerobot.so101 import make_so101_eval_env

    env_cfg = SO101Env(image_obs=True, episode_length=8)
    policy_cfg = PreTrainedConfig.from_pretrained(ckpt)
    policy_cfg.pretrained_path, policy_cfg.device = ckpt, "cpu"
    policy = make_policy(policy_cfg, env_cfg=env_cfg)  # as lerobot_eval.eval_main does
    pre, post = make_pre_post_processors(policy_cfg, pretrained_path=str(ckpt))
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
    vec = make_so101_eval_env(env_cfg, n_envs=1)["so101"][0]
    try:
        with torch.no_grad():
            info = eval_policy(vec, policy, env_pre, env_post, pre, post, n_episodes=2, start_seed=0)
    finally:
        vec.close()
    eps = info["per_episode"]
    assert [e["episode_ix"] for e in eps] == [0, 1] and all(isinstance(e["success"], bool) for e in eps), eps
    assert policy.replans == 2  # 8 steps, replanning every 4: 2 chunks per episode


@pytest.mark.slow
def test_lerobot_record_loop_on_the_sim_robot(trained, tmp_path):
    ckpt, _ = trained
    _plugin()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import hw_to_dataset_features
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor import make_default_processors
    from lerobot.scripts.lerobot_record import record_loop

    from jopat_rl.envs.so101_robot import SimSO101Robot
    from jopat_rl.lerobot.modeling_jopat import JOPATLeRobotPolicy
    from jopat_rl.lerobot.so101 import EE_ACTION_NAMES, EEDeltaToJoints

    policy = JOPATLeRobotPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    robot = SimSO101Robot(image_size=SIZE)
    robot.connect()
    feats = {**hw_to_dataset_features(robot.observation_features, "observation", use_video=False),
             "action": {"dtype": "float32", "shape": (4,), "names": list(EE_ACTION_NAMES)}}
    ds = LeRobotDataset.create("local/jopat_record", fps=10, features=feats, root=tmp_path / "rec",
                               robot_type=robot.robot_type, use_videos=False)
    teleop_proc, _, obs_proc = make_default_processors()
    to_joints = EEDeltaToJoints()
    sent, events, steps = [], {"exit_early": False}, 6

    def robot_action_processor(action_obs):
        sent.append(to_joints(action_obs))
        events["exit_early"] = len(sent) == steps  # the loop's own early exit (the keyboard's, on a real arm)
        return sent[-1]

    before = robot.get_observation()
    try:
        record_loop(robot=robot, events=events, fps=10, teleop_action_processor=teleop_proc,
                    robot_action_processor=robot_action_processor, robot_observation_processor=obs_proc,
                    dataset=ds, policy=policy, preprocessor=pre, postprocessor=post, control_time_s=120,
                    single_task="pick the cube")
        ds.save_episode()
        after = robot.get_observation()
    finally:
        robot.disconnect()
    ds.finalize()
    assert len(sent) == steps and ds.meta.total_frames == steps
    assert policy.replans == 2  # 6 steps, replanning every executed_prefix = 4
    assert any(abs(after[k] - before[k]) > 1e-3 for k in before if k.endswith(".pos")), "the arm did not move"

"""Real LeRobot datasets, written with lerobot's own API, through the finetune recipe (issue 14).

* A two-camera dataset (``observation.images.front`` / ``observation.images.wrist``, 6-d
  ``observation.state``, 6-d ``action``, a ``task`` string) trains with both cameras and the state
  through the documented command of docs/data.md (``recipes.finetune.main`` with ``data.kind=lerobot``).
* A dataset in the layout of the community LeRobot conversions of LIBERO (``observation.images.image``,
  ``observation.images.wrist_image``, 8-d ``observation.state``, 7-d ``action``, ``task``, 10 fps,
  10 tasks) trains with task conditioning, and ``data.demos_per_task`` keeps exactly that many
  episodes of every task.

The references are independent of the code under test: the frames, states and tasks the test wrote.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import numpy as np
import pytest
import torch

from jopat_rl import keys as K

ROOT = Path(__file__).resolve().parents[1]
FRONT, WRIST = "observation.images.front", "observation.images.wrist"
LIBERO_TASKS = [f"libero task {i}: put object {i} in the basket" for i in range(10)]


def _image(rng, size, shift):
    import cv2

    base = cv2.GaussianBlur(rng.uniform(0, 255, (size, 2 * size, 3)).astype(np.float32), (0, 0), 2)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)  # smooth: codec-friendly
    return lambda t: np.ascontiguousarray(base[:, shift + t:shift + t + size])


def make_two_camera_dataset(root, n_eps=2, T=10, size=32, repo_id="local/two_cam", videos=True):
    """lerobot's own writer: LeRobotDataset.create, add_frame, save_episode, finalize. The wrist camera
    sees a different (darker, differently textured) scene so the two views cannot be confused.
    ``videos=False`` stores the frames as images in the parquet files (no encoding: quicker)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    video = {"dtype": "video" if videos else "image", "shape": (size, size, 3),
             "names": ["height", "width", "channels"]}
    feats = {FRONT: video, WRIST: dict(video), "observation.state": {"dtype": "float32", "shape": (6,), "names": None},
             "action": {"dtype": "float32", "shape": (6,), "names": None}}
    ds = LeRobotDataset.create(repo_id, fps=10, features=feats, root=root, use_videos=videos, vcodec="h264")
    rng = np.random.default_rng(0)
    front, wrist = _image(rng, size, 0), _image(rng, size, 3)
    states, actions = np.zeros((n_eps, T, 6), np.float32), np.zeros((n_eps, T, 6), np.float32)
    for e in range(n_eps):
        for t in range(T):
            states[e, t] = [e, t, 2 * t, -t, 0.5, 10 + t]
            actions[e, t] = [t, -t, e, 0.1 * t, 1, -1]
            ds.add_frame({FRONT: front(t + e), WRIST: (wrist(t) // 3), "observation.state": states[e, t],
                          "action": actions[e, t], "task": "stack the cubes"})
        ds.save_episode()
    ds.finalize()
    return states, actions


def make_libero_layout_dataset(root, per_task=2, T=5, size=32, repo_id="local/libero_goal_lerobot"):
    """The community LIBERO conversions' layout: two cameras ``image`` / ``wrist_image``, 8-d state,
    7-d action, 10 fps, 10 tasks as strings; the episodes of the tasks interleave (task of episode e
    is e % 10), as a converted suite does not group them."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # the features of a v3 LIBERO conversion (e.g. fracapuano/libero's meta/info.json: images stored in the
    # parquet files, 256x256 there); lerobot's own LIBERO draft stores the same keys as "video"
    img = {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channel"]}
    feats = {"observation.images.image": img, "observation.images.wrist_image": dict(img),
             "observation.state": {"dtype": "float32", "shape": (8,),
                                   "names": {"motors": ["x", "y", "z", "rx", "ry", "rz", "rw", "gripper"]}},
             "action": {"dtype": "float32", "shape": (7,),
                        "names": {"motors": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]}}}
    ds = LeRobotDataset.create(repo_id, fps=10, features=feats, root=root, use_videos=False)
    rng = np.random.default_rng(1)
    agent, wrist = _image(rng, size, 0), _image(rng, size, 5)
    tasks = []
    for e in range(per_task * len(LIBERO_TASKS)):
        task = LIBERO_TASKS[e % len(LIBERO_TASKS)]
        for t in range(T):
            ds.add_frame({"observation.images.image": agent(t + e % 7), "observation.images.wrist_image": wrist(t),
                          "observation.state": np.full(8, e + 0.1 * t, np.float32),
                          "action": np.full(7, 0.01 * t, np.float32), "task": task})
        ds.save_episode()
        tasks.append(task)
    ds.finalize()
    return tasks


def _cfg(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "finetune"), version_base=None):
        return compose(config_name="config", overrides=overrides)


def _tiny_run(tmp_path):
    return [f"run_dir={tmp_path}/run", f"work_dir={tmp_path}/cache", "device=cpu", "progress=false",
            "+model.depth=1", "finetune.steps=2", "finetune.batch_size=2", "finetune.warmup_steps=1",
            "finetune.ckpt_every=0", "finetune.log_every=1", "eval.episodes=0"]


def two_camera_overrides(root):
    """The command of docs/data.md ("LeRobot datasets"), as Hydra overrides."""
    return ["data.kind=lerobot", "+data.repo_id=local/two_cam", f"+data.root={root}",
            f"+data.camera_key=[{FRONT},{WRIST}]", "+data.state_key=observation.state",
            "+model.num_views=2", "+model.state_dim=6"]


def test_docs_show_the_two_camera_command():
    doc = (ROOT / "docs" / "data.md").read_text()
    for o in two_camera_overrides("/path/to/two_cam"):
        assert o in doc, f"docs/data.md lacks the override {o!r} of the two-camera command"
    assert "python -m recipes.finetune.main" in doc


@pytest.mark.slow
def test_two_camera_dataset_with_state_trains_through_the_finetune_recipe(tmp_path, one_thread):
    """Issue 14, point 1: both cameras and the state reach the model through the documented command
    (slow: 10-60 s here, most of it lerobot encoding the two cameras' videos on the loaded CPU)."""
    from jopat_rl.modules import JOPATWorldModel
    from recipes.common import stages
    from recipes.finetune import main as ft

    states, actions = make_two_camera_dataset(tmp_path / "ds")
    cfg = _cfg(two_camera_overrides(tmp_path / "ds") + _tiny_run(tmp_path))
    res = ft.run(cfg)
    assert res["steps"] == 2 and np.isfinite(res["final_loss"])
    model = JOPATWorldModel.load(res["model_ema"])
    assert (model.cfg.num_views, model.cfg.state_dim, model.cfg.action_dim) == (2, 6, 6)
    # the state normaliser was fitted on the written states: they map into [-1, 1], the extremes onto it
    s = model.state_norm.normalize(torch.from_numpy(states[:, :-1]).reshape(-1, 6))
    assert s.min() >= -1 - 1e-5 and s.max() <= 1 + 1e-5 and s.abs().max() > 0.99

    # the batches the recipe trained on: both views, the anchor's state, 6-d actions
    data = stages.make_data(cfg, demos=True, videos=False, batch_size=8, progress=False)
    b = data.sampler("demo")()
    assert b[K.PIXELS_HISTORY].shape == (8, 2, 2, 3, 64, 64) and b[K.PIXELS_HISTORY].dtype == torch.uint8
    e, t = b["episode"], b["step"]
    torch.testing.assert_close(b[K.STATE], torch.from_numpy(states)[e, t])
    torch.testing.assert_close(b[K.ACTION_CHUNK][:, 0], torch.from_numpy(actions)[e, t])
    front, wrist = b[K.PIXELS_HISTORY][:, :, 0].float().mean(), b[K.PIXELS_HISTORY][:, :, 1].float().mean()
    assert wrist < 0.5 * front, (front, wrist)  # view 1 is the (darker) wrist camera the test wrote
    assert data.info["cameras"] == [FRONT, WRIST] and data.info["state_dim"] == 6


def test_libero_layout_trains_with_tasks_and_per_task_subsets(tmp_path, one_thread):
    """Issue 14, point 4 (7-20 s here, 20 episodes written by lerobot): the community LIBERO layout
    trains with task conditioning, and demos_per_task keeps exactly that many episodes per task."""
    from jopat_rl.data.sources import LeRobotSource
    from recipes.common import stages
    from recipes.common.recipe_config import RecipeConfigError
    from recipes.finetune import main as ft

    root = tmp_path / "libero"
    written = make_libero_layout_dataset(root)
    for n in (1, 2):
        src = LeRobotSource("local/libero_goal_lerobot", root, demos_per_task=n)
        counts = {t: sum(written[e] == t for e in src.episode_ids()) for t in LIBERO_TASKS}
        assert counts == {t: n for t in LIBERO_TASKS}
        # the first n episodes of each task, in episode order (independent of the source: from what was written)
        want = sorted(e for t in LIBERO_TASKS for e in [i for i, w in enumerate(written) if w == t][:n])
        assert src.episode_ids() == want
    with pytest.raises(ValueError, match=r"demos_per_task=3: .* fewer episodes"):
        LeRobotSource("local/libero_goal_lerobot", root, demos_per_task=3)
    two = LeRobotSource("local/libero_goal_lerobot", root, tasks=LIBERO_TASKS[3:5], demos_per_task=1)
    assert [written[e] for e in two.episode_ids()] == [LIBERO_TASKS[3], LIBERO_TASKS[4]]

    names = "[" + ",".join(f"'{t}'" for t in reversed(LIBERO_TASKS)) + "]"  # another order than the dataset's
    overrides = ["data.kind=lerobot", "+data.repo_id=local/libero_goal_lerobot", f"+data.root={root}",
                 "+data.camera_key=[observation.images.image,observation.images.wrist_image]",
                 "+data.state_key=observation.state", "+data.demos_per_task=1",
                 "+model.num_views=2", "+model.state_dim=8", "+model.task_conditioning=embedding",
                 f"+model.task_names={names}"] + _tiny_run(tmp_path)
    cfg = _cfg(overrides)
    res = ft.run(cfg)
    assert res["steps"] == 2 and np.isfinite(res["final_loss"])
    data = stages.make_data(cfg, demos=True, videos=False, batch_size=16, progress=False)
    assert data.info["episodes"] == 10 and data.info["action_dim"] == 7
    b = data.sampler("demo")()
    want = torch.tensor([list(reversed(LIBERO_TASKS)).index(written[e]) for e in b["episode"].tolist()])
    assert torch.equal(b[K.TASK_INDEX], want)
    # a model whose task_names lack a dataset task is refused before any track work, naming the tasks
    with pytest.raises(RecipeConfigError, match=r"model.task_names .* lacks the tasks"):
        ft.run(_cfg(overrides[:-len(_tiny_run(tmp_path)) - 1] + ["+model.task_names=[a]"] + _tiny_run(tmp_path)))


def test_multi_task_lerobot_data_turns_the_task_embedding_on_by_default(tmp_path, one_thread):
    """Without model.task_conditioning, data of several tasks reports its task strings and its windows
    carry task_index, so the stage's model gets the learned embedding over the dataset's task order."""
    from jopat_rl.data.sources import LeRobotSource
    from recipes.common import stages

    root = tmp_path / "libero"
    written = make_libero_layout_dataset(root, per_task=1)
    cfg = _cfg(["data.kind=lerobot", "+data.repo_id=local/libero_goal_lerobot", f"+data.root={root}",
                "+data.camera_key=observation.images.image", "+data.state_key=observation.state",
                "+model.state_dim=8"] + _tiny_run(tmp_path))
    data = stages.make_data(cfg, demos=True, videos=False, batch_size=4, progress=False)
    order = LeRobotSource("local/libero_goal_lerobot", root).tasks
    assert data.info["task_names"] == order and sorted(order) == sorted(LIBERO_TASKS)
    b = data.sampler("demo")()
    assert torch.equal(b[K.TASK_INDEX], torch.tensor([order.index(written[e]) for e in b["episode"].tolist()]))
    model_cfg = stages.model_config(cfg, data)
    assert model_cfg.task_conditioning == "embedding" and list(model_cfg.task_names) == order


# --- multi-view conditioning (JOPATConfig.num_views) ------------------------------------------------

def _reference_encoding(enc, cfg, px, view_embed=None):
    """c_t computed by hand from the encoder's own sub-modules: trunk per frame, (+ view embedding),
    concatenation in (time, view) order, projection."""
    from jopat_rl.modules.observation_encoder import IMAGENET_MEAN, IMAGENET_STD

    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    feats = []
    for b in range(px.shape[0]):
        row = []
        for t in range(px.shape[1]):
            views = [px[b, t]] if px.ndim == 5 else list(px[b, t])
            for v, frame in enumerate(views):
                f = enc.backbone(((frame.float() / 255 - mean) / std)[None])[0]
                row.append(f if view_embed is None else f + view_embed[v])
        feats.append(torch.cat(row))
    return enc.proj(torch.stack(feats))


def test_one_view_is_the_paper_encoder_and_two_views_use_both(one_thread):
    from jopat_rl import JOPATConfig
    from jopat_rl.modules import ObservationEncoder

    torch.manual_seed(0)
    one = ObservationEncoder(JOPATConfig.tiny())
    names = [n for n, _ in one.named_parameters()]
    assert not any("view" in n for n in names)  # one view: no new parameter
    assert one.proj[0].in_features == 2 * 512
    px = torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        torch.testing.assert_close(one(px), _reference_encoding(one, one.cfg, px))
    two = ObservationEncoder(JOPATConfig.tiny(num_views=2))
    assert two.proj[0].in_features == 2 * 2 * 512 and two.view_embed.shape == (2, 512)
    with torch.no_grad():
        two.view_embed.normal_()
        px2 = torch.randint(0, 256, (2, 2, 2, 3, 64, 64), dtype=torch.uint8)
        out = two(px2)
        torch.testing.assert_close(out, _reference_encoding(two, two.cfg, px2, two.view_embed))
        other = px2.clone()
        other[:, :, 1] = 255 - other[:, :, 1]  # only the second camera changes
        assert (two(other) - out).abs().max() > 1e-4
    with pytest.raises(ValueError, match=r"pixels_history.*\[2, 2, 3, 64, 64\]"):
        two(px)  # a one-view batch for a two-view model
    with pytest.raises(ValueError, match="num_views=0 must be at least 1"):
        JOPATConfig.tiny(num_views=0)


def test_two_view_model_with_state_trains_and_acts(one_thread):
    """The loss and the policy take the multi-view history and the state (state_dim > 0 used to die
    with "key 'state' is missing" because the windows dropped it)."""
    from tensordict import TensorDict

    from jopat_rl import JOPATConfig
    from jopat_rl.data.windows import WindowSpec, build_window_samples
    from jopat_rl.modules import JOPATWorldModel, make_jopat_policy
    from jopat_rl.objectives import JOPATLoss

    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(depth=1, num_views=2, state_dim=6, action_dim=6)
    T = 24
    px = torch.randint(0, 256, (T, 2, 3, 64, 64), dtype=torch.uint8)
    ep = TensorDict({K.PIXELS: px[:, 0], K.VIEWS: px, K.ACTION: torch.randn(T, 6), K.STATE: torch.randn(T, 6)}, [T])
    s = build_window_samples(ep, None, WindowSpec.from_config(cfg))
    assert s[K.PIXELS_HISTORY].shape == (T - 1, 2, 2, 3, 64, 64)
    torch.testing.assert_close(s[K.STATE], ep[K.STATE][:-1])
    batch = s[:4]
    model = JOPATWorldModel(cfg.replace(variant="action_only"))
    loss = JOPATLoss(model)
    out = loss(batch)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    assert torch.isfinite(total)
    total.backward()  # (the DiT's adaLN-zero init gives the conditioning no gradient at step 0)
    with torch.no_grad():  # the conditioning c_t depends on the state and on the second camera
        c = model.encode_observation(batch[K.PIXELS_HISTORY], batch[K.STATE])
        assert (model.encode_observation(batch[K.PIXELS_HISTORY], batch[K.STATE] + 1) - c).abs().max() > 1e-5
        wrist = batch[K.PIXELS_HISTORY].clone()
        wrist[:, :, 1] = 255 - wrist[:, :, 1]
        assert (model.encode_observation(wrist, batch[K.STATE]) - c).abs().max() > 1e-5
    with pytest.raises(KeyError, match="state"):
        loss(batch.exclude(K.STATE))
    policy = make_jopat_policy(model.eval(), seed=0)
    td = policy(TensorDict({K.PIXELS_HISTORY: batch[K.PIXELS_HISTORY][:1], K.STATE: batch[K.STATE][:1],
                            "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1]))
    assert td[K.ACTION].shape == (1, 6) and torch.isfinite(td[K.ACTION]).all()
    with pytest.raises(ValueError, match=r"expected shape \[1, 2, 2, 3, 64, 64\]"):
        policy(TensorDict({K.PIXELS_HISTORY: batch[K.PIXELS_HISTORY][:1, :, 0], K.STATE: batch[K.STATE][:1],
                           "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1]))

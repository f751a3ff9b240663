"""One camera convention for Meta-World: a recipe-trained model, evaluated in ``MetaWorldEnv`` with its
defaults, sees the same upright frames it was trained on."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from jopat_rl import JOPATConfig  # noqa: E402
from jopat_rl import keys as K  # noqa: E402
from jopat_rl.data.windows import WindowSpec  # noqa: E402
from recipes.common import builders  # noqa: E402

pytest.importorskip("metaworld")

TASK, SEED, STEPS = "button-press-topdown-v3", 3, 24  # the quickstart task; no success within 24 steps


def _replay(env, layout: int, seed: int, actions: torch.Tensor):
    """Reset ``env`` (a MetaWorldEnv, possibly transformed) at ``layout`` after ``set_seed(seed)`` and step it
    through ``actions``; return the tensordicts the policy sees before each action."""
    base = getattr(env, "base_env", env)
    base.layout = layout
    env.set_seed(seed)
    it = iter(actions)
    td = env.rollout(len(actions), lambda td: td.set(K.ACTION, next(it)), break_when_any_done=False)
    assert td.batch_size[0] == len(actions) and not td["next", "done"][:-1].any()  # one episode, no reset
    return td


def test_recipe_training_frames_are_the_eval_env_frames_upright(tmp_path, monkeypatch):
    from jopat_rl.data.sources import MetaWorldExpertSource

    cfg = JOPATConfig.tiny()  # 64x64, 10x10 track grid
    rollouts = []
    real_rollout = MetaWorldExpertSource.rollout
    monkeypatch.setattr(MetaWorldExpertSource, "rollout",
                        lambda self, i: rollouts.append(i) or real_rollout(self, i))
    data = builders.make_metaworld_data(
        task=TASK, num_demos=1, video_tasks=[], videos_per_task=0, steps=STEPS, camera="corner",
        image_size=cfg.image_size, grid_size=cfg.track_grid[0], work_dir=tmp_path, batch_size=4,
        spec=WindowSpec.from_config(cfg), seed=SEED, progress=False)
    assert rollouts == [0], "MemoSource: each episode is collected once (tracks and samples share it)"
    # every training window, frames gathered from the store as the replay buffer's sampler does
    windows = data.demo.storage[:]
    assert (windows["episode"] == 0).all() and len(windows) == STEPS - 1
    history = data.store[windows[K.PIXELS_HISTORY + "_index"]]  # [n, 2, 3, 64, 64]
    actions = data.demo_actions  # the episode's actions in order (one demo)
    assert actions.shape == (STEPS, 4)

    # the recipe's evaluation env (MetaWorldEnv defaults + policy transforms), same layout, seed and actions
    env = builders.make_eval_env_factory(cfg, "corner", max_steps=STEPS)(task=TASK, seed=SEED)
    try:
        seen = _replay(env, layout=0, seed=SEED, actions=actions)
    finally:
        env.close()
    steps = windows["step"]
    assert torch.equal(seen[K.PIXELS_HISTORY][steps], history), "the policy input at step t is the training window"
    frames = seen[K.PIXELS]  # [STEPS, 3, 64, 64]
    assert torch.equal(frames[steps], history[:, -1])

    # upright: the raw render (rotate_180=False) is their 180-degree flip, and the raw render is the
    # upside-down one (in it, the empty background behind the scene lies below the table), so in the
    # training and evaluation frames the table is at the bottom
    from jopat_rl.envs.metaworld import MetaWorldEnv

    raw = MetaWorldEnv(TASK, seed=SEED, image_size=cfg.image_size, max_steps=STEPS, rotate_180=False)
    try:
        raw_frames = _replay(raw, layout=0, seed=SEED, actions=actions)[K.PIXELS]
        assert torch.equal(frames, raw_frames.flip(-1, -2))
        raw.reset()
        r = mujoco.Renderer(raw.mj_model, cfg.image_size, cfg.image_size)
        r.update_scene(raw.mj_data, camera="corner")
        r.enable_segmentation_rendering()
        seg = r.render()[..., 0]
        r.close()
    finally:
        raw.close()
    rows = np.broadcast_to(np.arange(cfg.image_size)[:, None], seg.shape)
    table = np.isin(seg, np.nonzero(raw.mj_model.geom_bodyid == raw.mj_model.body("tablelink").id)[0])
    sky = seg < 0
    assert table.sum() > 100 and sky.sum() > 100
    assert rows[sky].mean() > rows[table].mean() + 10, "the raw corner render has the background below the table"

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from jopat_rl.envs.metaworld import MetaWorldEnv, make_metaworld_env  # noqa: E402
from jopat_rl.experts import make_metaworld_expert  # noqa: E402
from jopat_rl.keys import PIXELS, PIXELS_HISTORY, STATE, SUCCESS  # noqa: E402

TASKS = ["reach-v3", "push-v3", "drawer-open-v3", "button-press-v3", "door-open-v3"]


@pytest.fixture
def env():
    e = make_metaworld_env("reach-v3", seed=0, image_size=64, sim_state=True)
    yield e
    e.close()


def test_specs_and_key_contract(env):
    check_env_specs(env)
    td = env.rollout(4)
    assert td[PIXELS].dtype == torch.uint8 and td[PIXELS].shape == (4, 3, 64, 64)
    assert td[STATE].shape == (4, 39) and td[STATE].dtype == torch.float32
    assert td["next", SUCCESS].dtype == torch.bool and td["next", SUCCESS].shape == (4, 1)


def test_default_image_size_is_224():
    e = MetaWorldEnv("reach-v3")
    try:
        assert e.reset()[PIXELS].shape == (3, 224, 224)
    finally:
        e.close()


def test_corner_frames_are_rotated_upright(env):
    env.reset()
    raw_env = MetaWorldEnv("reach-v3", seed=0, image_size=64, rotate_180=False)
    try:
        raw_env.reset()
        # same layout (seed 0, first reset) -> same scene, so frames differ exactly by 180 degrees
        np.testing.assert_array_equal(env.render_rgb(), raw_env.render_rgb()[::-1, ::-1])
        assert env.rotate_180 and not MetaWorldEnv("reach-v3", camera="topview", pixels=False).rotate_180
    finally:
        raw_env.close()


def test_ground_truth_projection_lands_on_the_gripper(env):
    """The sim-state camera model projects the hand into the (rotated) image where the gripper is drawn."""
    td = env.reset()
    K = td["sim", "cam_intrinsics"].double().numpy()
    T = td["sim", "cam_extrinsics"].double().numpy()
    hand = env.mj_data.body("hand").xpos
    p = K @ (T[:3, :3] @ hand + T[:3, 3])
    u, v = p[0] / p[2], p[1] / p[2]
    assert 0 <= u < 64 and 0 <= v < 64
    # the hand must be in the lower-left part of the upright corner view (it is upper-right when upside-down)
    img = td[PIXELS].permute(1, 2, 0).numpy().astype(int)
    red = (img[..., 0] > 120) & (img[..., 1] < 80) & (img[..., 2] < 80)  # Sawyer is red
    ys, xs = np.nonzero(red)
    d = np.min(np.hypot(xs - u, ys - v))
    assert d < 6, f"projected hand at ({u:.1f}, {v:.1f}) is {d:.1f} px from any red robot pixel"


def test_sim_state_physics_vector_and_settable_layout():
    from jopat_rl.tracks.sim_ground_truth import physics_state_size

    e = MetaWorldEnv("push-v3", seed=2, pixels=False, sim_state=True, layout=3)
    try:
        td = e.reset()
        phys = td["sim", "physics_state"]
        assert phys.dtype == torch.float64 and phys.shape == (physics_state_size(e.mj_model),)
        assert e.current_layout == 3 and e.num_layouts == 50 and e.fps == 80.0
        e.layout = 7
        obj7 = e.reset()[STATE][4:7]
        assert e.current_layout == 7 and not torch.allclose(obj7, td[STATE][4:7])
        with pytest.raises(ValueError, match="layout must be in"):
            e.layout = 50
    finally:
        e.close()


def test_seeded_layouts_are_reproducible_and_vary():
    a, b = MetaWorldEnv("push-v3", seed=3, pixels=False), MetaWorldEnv("push-v3", seed=3, pixels=False)
    try:
        s_a = [a.reset()[STATE] for _ in range(3)]
        s_b = [b.reset()[STATE] for _ in range(3)]
        for x, y in zip(s_a, s_b):
            torch.testing.assert_close(x, y)
        assert not torch.allclose(s_a[0][36:], s_a[1][36:]) or not torch.allclose(s_a[0][4:7], s_a[1][4:7])
        a.set_seed(3)
        torch.testing.assert_close(a.reset()[STATE], s_a[0])
    finally:
        a.close()
        b.close()


def test_done_at_max_steps():
    e = MetaWorldEnv("reach-v3", pixels=False, max_steps=7)
    try:
        td = e.rollout(20, break_when_any_done=True)
        assert td.shape[0] == 7 and td["next", "truncated"][-1].item()
    finally:
        e.close()


def test_frame_history():
    e = make_metaworld_env("reach-v3", image_size=32, frame_history=2)
    try:
        td = e.rollout(3)
        assert td[PIXELS_HISTORY].shape == (3, 2, 3, 32, 32)
        torch.testing.assert_close(td["next", PIXELS_HISTORY][1, 0], td[PIXELS][1])
        torch.testing.assert_close(td["next", PIXELS_HISTORY][1, 1], td["next", PIXELS][1])
    finally:
        e.close()


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="camera"):
        MetaWorldEnv("reach-v3", camera="nope")
    with pytest.raises(ValueError, match="39"):
        make_metaworld_expert("reach-v3")(__import__("tensordict").TensorDict(state=torch.zeros(5), batch_size=[]))


@pytest.mark.parametrize("task", ["reach-v3", "button-press-v3"])
def test_expert_succeeds_through_collector(task):
    env = make_metaworld_env(task, seed=0, pixels=False)
    collector = Collector(env, make_metaworld_expert(task), frames_per_batch=200, total_frames=-1,
                          trajs_per_batch=3, traj_format="cat")
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    ids = batch["collector", "traj_ids"]
    wins = [bool(batch["next", SUCCESS][ids == i].any()) for i in ids.unique()]
    assert sum(wins) >= 3, wins


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_90_percent_with_pixels(task):
    from functools import partial

    from jopat_rl.evaluation import evaluate

    report = evaluate({task: make_metaworld_expert(task)}, partial(make_metaworld_env, image_size=64),
                      episodes=10, seeds=[0])
    assert report[task].success_rate >= 0.9

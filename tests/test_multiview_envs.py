"""Several cameras in the evaluation envs, for a ``JOPATConfig.num_views = 2`` model.

Independent references: each view of a several-camera env equals the ``"pixels"`` of a one-camera env of
that camera at the same layout and actions (the one-camera orientation is checked in
tests/test_camera_convention.py); LIBERO's views equal robosuite's raw renders rotated by 180 degrees,
the orientation of the training data (LiberoHDF5Source, the LeRobot conversions). The policy test swaps
the views and sees the action change, so both views reach the model. Meta-World parts run by default
(64x64, a few steps); LIBERO parts build an env (6-10 s each): ``@pytest.mark.slow``.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402

from jopat_rl import JOPATConfig  # noqa: E402
from jopat_rl.envs.metaworld import MetaWorldEnv, make_metaworld_env  # noqa: E402
from jopat_rl.modules import JOPATWorldModel, make_jopat_policy  # noqa: E402
from jopat_rl.transforms import make_policy_transforms  # noqa: E402

CAMS = ("corner", "gripperPOV")  # upside-down corner (rotated), upright gripper camera


def _model(cfg):
    torch.manual_seed(0)
    model = JOPATWorldModel(cfg).eval()
    model.action_norm.set_stats(-torch.ones(cfg.action_dim), torch.ones(cfg.action_dim))
    for p in model.parameters():  # adaLN-zero and zero heads: a fresh model's actions ignore the frames
        if not p.any():
            torch.nn.init.normal_(p, std=0.05)
    for p in model.action_head.parameters():  # non-trivial chunks
        torch.nn.init.normal_(p, std=0.5)
    return model


@pytest.fixture(scope="module")
def two_view():
    cfg = JOPATConfig.tiny(depth=1, num_views=2)
    return cfg, _model(cfg)


def _action(model, td, seed=0):
    """One fresh policy call (same seed: same diffusion noise) on a copy of ``td``."""
    policy = make_jopat_policy(model, seed=seed)
    with torch.no_grad():
        return policy(td.clone())["action"]


def test_metaworld_views_are_the_single_camera_frames(one_thread):
    multi = make_metaworld_env("reach-v3", seed=0, image_size=64, frame_history=2, cameras=CAMS, layout=3)
    singles = [MetaWorldEnv("reach-v3", seed=0, camera=c, image_size=64, layout=3) for c in CAMS]
    td = multi.reset()
    refs = [s.reset()["pixels"] for s in singles]
    assert td["views"].shape == (2, 3, 64, 64) and td["pixels_history"].shape == (2, 2, 3, 64, 64)
    assert torch.equal(td["pixels"], refs[0])
    for v in range(2):
        assert torch.equal(td["views"][v], refs[v]), CAMS[v]
        assert torch.equal(td["pixels_history"][0, v], refs[v]) and torch.equal(td["pixels_history"][1, v], refs[v])
    assert not torch.equal(refs[0], refs[1])
    action = torch.tensor([0.5, -0.3, 0.2, 0.0])
    out = multi.step(td.set("action", action))["next"]
    for v, s in enumerate(singles):
        nxt = s.step(TensorDict({"action": action}, []))["next", "pixels"]
        assert not torch.equal(nxt, refs[v])  # the arm moved: the history's two frames differ
        # CatFrames stacks along time (dim -5): [o_{t-1}, o_t] per view
        assert torch.equal(out["pixels_history"][1, v], nxt), CAMS[v]
        assert torch.equal(out["pixels_history"][0, v], refs[v]), CAMS[v]
    for e in (multi, *singles):
        e.close()


def test_metaworld_two_view_policy_reads_both_views(two_view, one_thread):
    cfg, model = two_view
    env = make_metaworld_env("reach-v3", seed=0, image_size=cfg.image_size, cameras=CAMS, config=cfg,
                             terminate_on_success=False)
    td = env.rollout(3, make_jopat_policy(model, seed=0))
    assert td["pixels_history"].shape == (3, 2, 2, 3, 64, 64) and td["action"].shape == (3, 4)
    obs = env.reset()
    a = _action(model, obs)
    assert torch.equal(a, _action(model, obs))  # control: same input, same seed, same action
    swapped = obs.clone().set("pixels_history", obs["pixels_history"][:, [1, 0]])
    assert not torch.allclose(a, _action(model, swapped))
    env.close()


def test_view_count_mismatch_is_refused(two_view, one_thread):
    cfg, _ = two_view
    with pytest.raises(ValueError, match=r"num_views=2 .*cameras are \['corner'\]"):
        make_metaworld_env("reach-v3", image_size=64, config=cfg)
    with pytest.raises(ValueError, match=r"num_views=1 .*cameras are \['corner', 'gripperPOV'\]"):
        make_metaworld_env("reach-v3", image_size=64, cameras=CAMS, config=cfg.replace(num_views=1))
    # the transforms side: an env built without the config is refused when its specs are first read
    env = TransformedEnv(MetaWorldEnv("reach-v3", image_size=64), make_policy_transforms(cfg))
    with pytest.raises(ValueError, match=r"num_views=2 .*cameras are \['corner'\]"):
        env.reset()
    env = TransformedEnv(MetaWorldEnv("reach-v3", image_size=64, cameras=CAMS),
                         make_policy_transforms(cfg.replace(num_views=1)))
    with pytest.raises(ValueError, match=r"num_views=1 .*\['corner', 'gripperPOV'\]"):
        env.reset()
    # a frame history other than the model's is refused too, and the env it was found on is closed
    closed = []
    real_close = MetaWorldEnv.close
    try:
        MetaWorldEnv.close = lambda self, *a, **kw: closed.append(self) or real_close(self, *a, **kw)
        with pytest.raises(ValueError, match=r"frame_history=3 but the model's obs_history is 2"):
            make_metaworld_env("reach-v3", image_size=64, cameras=CAMS, config=cfg, frame_history=3)
    finally:
        MetaWorldEnv.close = real_close
    assert closed


def test_evaluate_recipe_factory_serves_a_two_view_model(two_view, one_thread):
    """``recipes/evaluate``'s Meta-World factory with ``env.camera=[corner, gripperPOV]``: the views of the
    env it builds are those of the direct env, and one camera for a 2-view model is refused."""
    from recipes.evaluate.utils import MetaWorldFactory, _camera

    cfg, _ = two_view
    env = MetaWorldFactory(cfg, _camera(list(CAMS)), 20)(task="reach-v3", seed=0)
    ref = make_metaworld_env("reach-v3", seed=0, image_size=cfg.image_size, cameras=CAMS, config=cfg)
    assert torch.equal(env.reset()["pixels_history"], ref.reset()["pixels_history"])
    with pytest.raises(ValueError, match=r"num_views=2 .*cameras are \['corner'\]"):
        MetaWorldFactory(cfg, "corner", 20)(task="reach-v3", seed=0).reset()
    for e in (env, ref):
        e.close()


# -- LIBERO ---------------------------------------------------------------------------------------
def _libero():  # LIBERO is an optional extra: skipped when absent
    return pytest.importorskip("libero.libero")


@pytest.mark.slow
def test_libero_two_views_layout_orientation_and_policy(two_view, one_thread):
    _libero()
    from jopat_rl.envs.libero import libero_control_env, make_libero_env

    cfg, model = two_view
    cfg_libero = cfg.replace(action_dim=7)
    model = _model(cfg_libero)
    env = make_libero_env("libero_spatial", 0, image_size=cfg.image_size, config=cfg_libero)
    td = env.reset()
    assert td["views"].shape == (2, 3, 64, 64) and td["pixels_history"].shape == (2, 2, 3, 64, 64)
    raw = libero_control_env(env).env._get_observations()  # robosuite's own bottom-up renders, same state
    for v, cam in enumerate(("agentview", "robot0_eye_in_hand")):
        up = torch.from_numpy(np.ascontiguousarray(raw[f"{cam}_image"][::-1, ::-1])).permute(2, 0, 1)
        assert torch.equal(td["views"][v], up), cam  # the HDF5 source's / LeRobot conversions' 180-degree turn
    assert torch.equal(td["views"][0], td["pixels"])
    out = env.rollout(2, make_jopat_policy(model, seed=0))
    assert out["next", "pixels_history"].shape == (2, 2, 2, 3, 64, 64) and out["action"].shape == (2, 7)
    a = _action(model, td)
    assert torch.equal(a, _action(model, td))
    assert not torch.allclose(a, _action(model, td.clone().set("pixels_history", td["pixels_history"][:, [1, 0]])))
    env.close()


@pytest.mark.slow
def test_libero_view_count_mismatch_is_refused_before_building(two_view, one_thread):
    _libero()
    import time

    from jopat_rl.envs.libero import make_libero_env

    cfg, _ = two_view
    t = time.perf_counter()
    with pytest.raises(ValueError, match=r"num_views=2 .*cameras are \['agentview'\]"):
        make_libero_env("libero_spatial", 0, image_size=64, config=cfg, cameras=("agentview",))
    with pytest.raises(ValueError, match=r"num_views=1 .*cameras are \['agentview', 'robot0_eye_in_hand'\]"):
        make_libero_env("libero_spatial", 0, image_size=64, config=cfg.replace(num_views=1),
                        cameras=("agentview", "robot0_eye_in_hand"))
    assert time.perf_counter() - t < 5.0  # refused before the 6-10 s env build

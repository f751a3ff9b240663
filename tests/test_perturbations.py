"""Meta-World OOD perturbations: seeded, composable, physics-neutral, and ground truth stays ground truth."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import dataclass  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from jopat_rl.envs.metaworld import make_metaworld_env  # noqa: E402
from jopat_rl.envs.perturbations import (  # noqa: E402
    CameraJitter,
    InsertBody,
    Lighting,
    Perturbation,
    Recolour,
    WidenInitRange,
    make_perturbation,
    parse_perturbations,
)
from jopat_rl.experts import make_metaworld_expert  # noqa: E402
from jopat_rl.tracks.sim_ground_truth import Anchors, SimGroundTruthTracker  # noqa: E402

pytest.importorskip("metaworld")


@dataclass
class Marker(Perturbation):
    """A user-defined perturbation: a fixed visual sphere (tests that the hooks compose)."""

    name: str = "marker"
    pos: tuple = (0.05, 0.65, 0.12)
    radius: float = 0.04

    def edit_spec(self, spec, env):
        b = spec.worldbody.add_body(name="test_marker", pos=list(self.pos))
        b.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[self.radius, 0, 0], rgba=[0, 0, 1, 1],
                   contype=0, conaffinity=0)


def _mask_centroid(mask):
    ys, xs = np.nonzero(mask)
    assert len(xs) > 20, "marker not visible"
    return np.array([xs.mean(), ys.mean()])


def test_parse_and_catalogue():
    ps = parse_perturbations("occluder+camera_jitter")
    assert [p.name for p in ps] == ["occluder", "camera_jitter"]
    ps = parse_perturbations(["lighting", {"name": "widen_init", "margin": 0.1}])
    assert isinstance(ps[1], WidenInitRange) and ps[1].margin == 0.1
    assert parse_perturbations("none") == [] and parse_perturbations(None) == []
    with pytest.raises(ValueError, match="unknown perturbation 'fog'"):
        make_perturbation("fog")


def test_camera_jitter_projection_matches_render_within_1px():
    size = 160
    env = make_metaworld_env("reach-v3", seed=3, image_size=size, layout=0, sim_state=True,
                             perturbations=[Marker(), CameraJitter(pos=0.05, rot_deg=4.0)])
    try:
        m, d = env.mj_model, env.mj_data
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "test_marker")
        gt = SimGroundTruthTracker(m, env.camera, size, size)
        centre = Anchors(np.array([bid], np.int32), np.zeros((1, 3)))
        seen = []
        for _ in range(3):
            td = env.reset()
            frame = gt.observe(d)  # depth + segmentation render of the jittered camera
            xy, _ = gt.project(frame, centre)
            err = np.abs(xy[0] - _mask_centroid(frame.body == bid)).max()
            assert err < 1.0, f"GT projection is {err:.2f} px off the rendered marker"
            # the env's own ("sim", ...) camera output, in the (rotated) "pixels" frame
            K, E = td["sim", "cam_intrinsics"].double().numpy(), td["sim", "cam_extrinsics"].double().numpy()
            pc = E[:3, :3] @ d.xpos[bid] + E[:3, 3]
            uv = (K @ pc)[:2] / pc[2]
            err2 = np.abs(uv - _mask_centroid((frame.body == bid)[::-1, ::-1])).max()
            assert err2 < 1.0, f"sim_state extrinsics projection is {err2:.2f} px off"
            # and the rendered RGB shows the (blue) marker there
            px = td["pixels"].permute(1, 2, 0).numpy().astype(int)
            blue = (px[..., 2] > 120) & (px[..., 0] < 60) & (px[..., 1] < 60)
            assert np.abs(_mask_centroid(blue) - uv).max() < 1.5
            seen.append(xy[0])
        assert np.ptp(np.stack(seen), axis=0).max() > 2.0, "the jitter must move the camera"
        gt.close()
    finally:
        env.close()


def test_occluder_hides_points_behind_it():
    size = 128
    occ = InsertBody(name="occluder", kind="occluder", target="object", fraction=0.25, lateral=0.0,
                     size=(0.05, 0.05, 0.05))
    env = make_metaworld_env("push-v3", seed=0, image_size=size, layout=0, perturbations=[occ])
    try:
        env.reset()
        m, d = env.mj_model, env.mj_data
        gt = SimGroundTruthTracker(m, env.camera, size, size)
        obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "obj")
        bid = occ.body_id(env)
        placed = m.body_pos[bid].copy()
        m.body_pos[bid] = [0, 0, -5]
        mujoco.mj_forward(m, d)
        clear = gt.observe(d)
        ys, xs = np.nonzero(clear.body == obj)
        assert len(xs) > 10
        queries = torch.tensor(np.stack([xs, ys], -1), dtype=torch.float32)
        anchors = gt.anchor(clear, queries)
        _, vis_clear = gt.project(clear, anchors)
        assert vis_clear.mean() > 0.95
        m.body_pos[bid] = placed
        mujoco.mj_forward(m, d)
        hidden = gt.observe(d)
        xy, vis = gt.project(hidden, anchors)
        assert vis.mean() < 0.05, f"{vis.mean():.2f} of the object's points still visible behind the occluder"
        assert (hidden.body[ys, xs] == bid).mean() > 0.9  # the render shows the occluder there
        np.testing.assert_allclose(xy, queries.numpy(), atol=1e-3)  # the points did not move, only hidden
        gt.close()
    finally:
        env.close()


def test_seeded_composable_and_physics_neutral():
    pert = "occluder+distractor+lighting+recolour"

    def run(seed, p):
        env = make_metaworld_env("push-v3", seed=seed, image_size=48, perturbations=parse_perturbations(p))
        td = env.rollout(12, make_metaworld_expert("push-v3"))
        env.close()
        return td

    a, b, c, plain = run(0, pert), run(0, pert), run(1, pert), run(0, None)
    assert torch.equal(a["pixels"], b["pixels"]), "same seed, same perturbed frames"
    assert not torch.equal(a["pixels"][0], c["pixels"][0])
    assert not torch.equal(a["pixels"][0], plain["pixels"][0])
    # visual-only perturbations do not change the dynamics: identical states and actions
    torch.testing.assert_close(a["next", "state"], plain["next", "state"])
    torch.testing.assert_close(a["action"], plain["action"])


def test_one_config_object_serves_several_envs():
    """Envs sharing config objects keep their own runtime state (nominal camera pose, lights,
    colours, last offset): interleaved resets give the same frames as separate config objects."""

    def configs():
        return [CameraJitter(pos=0.05, rot_deg=4.0), Lighting(), Recolour(), WidenInitRange(margin=0.05)]

    def envs(per_env_configs):
        return [make_metaworld_env("push-v3", seed=s, image_size=32, layout=0, perturbations=c)
                for s, c in zip((0, 1), per_env_configs)]

    shared = configs()
    together, apart = envs([shared, shared]), envs([configs(), configs()])
    try:
        assert together[0].perturbations.items[0] is together[1].perturbations.items[0]
        assert together[0].perturbations.states[0] is not together[1].perturbations.states[0]
        for _ in range(3):  # interleaved: each reset of one env happens between two of the other
            frames = []
            for a, b in zip(together, apart):
                frames.append(a.reset()["pixels"])
                assert torch.equal(frames[-1], b.reset()["pixels"]), "a shared config object shared runtime state"
                assert a.perturbations.states[3].last_offset == b.perturbations.states[3].last_offset
            assert not torch.equal(*frames), "seeds 0 and 1 draw different perturbations"
        assert shared == configs(), "the envs do not write to their config objects"
    finally:
        for env in together + apart:
            env.close()


def test_widen_init_range_bounds_and_expert_still_works():
    plain = make_metaworld_env("push-v3", seed=0, pixels=False, layout=2)
    base_xy = plain.reset()["state"][4:6].numpy()
    plain.close()
    env = make_metaworld_env("push-v3", seed=0, pixels=False, layout=2, perturbations=[WidenInitRange(margin=0.05)])
    w = env.perturbations.states[0]  # the env's runtime state (the config object is not written to)
    offs = []
    for _ in range(4):
        xy = env.reset()["state"][4:6].numpy()
        offs.append(xy - base_xy)
        np.testing.assert_allclose(offs[-1], w.last_offset, atol=2e-3)
    offs = np.stack(offs)
    assert (np.abs(offs) <= 0.05 + 2e-3).all() and np.abs(offs).max() > 0.01
    env.set_seed(0)
    again = make_metaworld_env("push-v3", seed=0, pixels=False, layout=2, perturbations=[WidenInitRange(margin=0.05)])
    np.testing.assert_allclose(again.reset()["state"][4:6].numpy() - base_xy, offs[0], atol=1e-6)
    again.close()
    td = env.rollout(150, make_metaworld_expert("push-v3"), break_when_any_done=True)
    assert td["next", "success"].any(), "the expert reads the state, so it still solves the widened layout"
    env.close()

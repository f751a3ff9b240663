"""Ground-truth tracker against the MuJoCo renderer (independent reference: rasterised markers)."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import torch

from jopat_rl.tracks.grid import query_grid
from jopat_rl.tracks.sim_ground_truth import SimGroundTruthTracker, get_physics_state

W = H = 128
SCENE = """
<mujoco>
  <visual><global offwidth="256" offheight="256"/><quality offsamples="0"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="floor" type="plane" size="3 3 .1" rgba=".5 .5 .5 1"/>
    <geom name="occluder" type="box" pos="0.3 -0.15 1.0" size=".2 .12 .01" rgba="0 0 1 1"/>
    <body name="box" pos="0 0 0">
      <freejoint/>
      <geom name="box" type="box" size=".1 .1 .1" rgba=".8 .8 .2 1"/>
      <geom name="marker" type="box" pos=".03 -.02 .101" size=".02 .02 .001" rgba="1 0 0 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def _quat(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(SCENE)
    d = mujoco.MjData(m)
    gt = SimGroundTruthTracker(m, "top", W, H)
    yield m, d, gt
    gt.close()


def _pose(m, d, pos, quat=(1, 0, 0, 0)):
    d.qpos[:3] = pos
    d.qpos[3:7] = quat
    mujoco.mj_forward(m, d)




def _seg_centroid(gt, d, geom_id):
    r = gt._renderer
    r.update_scene(d, camera=gt.cam_id)
    r.enable_segmentation_rendering()
    seg = r.render()
    r.disable_segmentation_rendering()
    ys, xs = np.nonzero((seg[..., 0] == geom_id) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)))
    assert len(xs) >= 10, "marker not drawn"
    return np.array([xs.mean(), ys.mean()])


def test_moving_body_point_projects_within_1px_of_rendered_marker(scene):
    m, d, gt = scene
    marker = m.geom("marker").id
    poses = [((0.0, 0.0, 0.2), _quat([0, 0, 1], 0.0)),
             ((0.05, -0.05, 0.25), _quat([0, 0, 1], 0.6)),
             ((-0.2, 0.15, 0.1), _quat([1, 1, 0], 0.35)),
             ((0.25, 0.3, 0.45), _quat([0.3, -1, 1], 0.5)),
             ((-0.35, -0.25, 0.3), _quat([0, 0, 1], -1.2))]
    frames, refs = [], []
    for pos, q in poses:
        _pose(m, d, pos, q)
        frames.append(gt.observe(d))
        refs.append(_seg_centroid(gt, d, marker))
    query = torch.tensor(refs[0], dtype=torch.float32)[None]
    res = gt.track(frames, query)
    err = (res.tracks[:, 0].numpy() - np.stack(refs))
    dist = np.linalg.norm(err, axis=-1)
    assert res.visibility[:, 0].all()
    assert dist.max() < 1.0, dist
    # the marker really moved (tens of pixels), so a constant prediction cannot pass
    assert np.linalg.norm(np.stack(refs) - refs[0], axis=-1).max() > 20


def test_same_result_from_physics_states(scene):
    m, d, gt = scene
    states = []
    for x in (0.0, 0.1, 0.2):
        _pose(m, d, (x, 0.0, 0.2))
        states.append(get_physics_state(m, d))
    q = torch.tensor([[64.0, 64.0], [70.0, 60.0]])
    a = gt.track(states, q)
    _pose(m, d, (0.0, 0.0, 0.2))
    frames = [gt.observe_state(s) for s in states]
    b = gt.track(frames, q)
    torch.testing.assert_close(a.tracks, b.tracks)
    assert torch.equal(a.visibility, b.visibility)
    # pure x translation of 0.1 m at depth 1.6 m with f = 64 / tan(22.5 deg): exact pinhole shift
    f = 64 / np.tan(np.deg2rad(22.5))
    shift = a.tracks[:, 0, 0] - 64.0
    np.testing.assert_allclose(shift.numpy(), [0.0, 0.1 * f / 1.7, 0.2 * f / 1.7], atol=0.05)


def test_occluded_point_is_invisible(scene):
    m, d, gt = scene
    marker = m.geom("marker").id
    _pose(m, d, (0.0, 0.0, 0.2))
    f0 = gt.observe(d)
    q = torch.tensor(_seg_centroid(gt, d, marker), dtype=torch.float32)[None]
    _pose(m, d, (0.38, -0.2, 0.2))  # under the occluder plate
    f1 = gt.observe(d)
    _pose(m, d, (0.0, 0.25, 0.2))  # visible again, elsewhere
    f2 = gt.observe(d)
    res = gt.track([f0, f1, f2], q)
    x, y = res.tracks[1, 0]
    assert 0 <= x < W and 0 <= y < H, "occluded point must still project inside the frame"
    assert f1.body[int(round(float(y))), int(round(float(x)))] == 0, "occluder (world body) is drawn there"
    assert res.visibility.tolist() == [[True], [False], [True]]


def test_self_occluded_point_fails_depth_test(scene):
    m, d, gt = scene
    _pose(m, d, (0.0, 0.0, 0.2))
    f0 = gt.observe(d)
    q = torch.tensor(_seg_centroid(gt, d, m.geom("marker").id), dtype=torch.float32)[None]
    _pose(m, d, (0.0, 0.0, 0.2), _quat([1, 0, 0], np.pi))  # marker now on the underside
    f1 = gt.observe(d)
    res = gt.track([f0, f1], q)
    x, y = res.tracks[1, 0]
    # the pixel shows the same body (the box's top face) but 0.2 m nearer: depth test must reject
    assert f1.body[int(round(float(y))), int(round(float(x)))] == m.body("box").id
    assert res.visibility[:, 0].tolist() == [True, False]


def test_out_of_frame_point_is_invisible(scene):
    m, d, gt = scene
    _pose(m, d, (0.0, 0.0, 0.2))
    f0 = gt.observe(d)
    q = torch.tensor([[64.0, 64.0], [5.0, 5.0]])  # box top; floor near the corner
    _pose(m, d, (1.5, 0.0, 0.2))  # box leaves the frame to the right
    f1 = gt.observe(d)
    res = gt.track([f0, f1], q)
    assert res.tracks[1, 0, 0] > W, res.tracks[1]
    assert res.visibility[:, 0].tolist() == [True, False]
    assert res.visibility[:, 1].tolist() == [True, True]  # static floor point stays visible
    torch.testing.assert_close(res.tracks[1, 1], q[1], atol=1e-3, rtol=0)


def test_bad_queries_raise(scene):
    m, d, gt = scene
    mujoco.mj_forward(m, d)
    f = gt.observe(d)
    with pytest.raises(ValueError, match=r"queries: expected shape \[N, 2\]"):
        gt.track([f], torch.zeros(3, 3))
    with pytest.raises(ValueError, match="camera 'nope' not found"):
        SimGroundTruthTracker(m, "nope", W, H)


def _marker_alone_centroid(renderer, d, cam_id, point, radius):
    """Render ONLY a sphere at ``point`` (scene geoms dropped) and return its pixel centroid."""
    renderer.update_scene(d, camera=cam_id)
    scn = renderer.scene
    scn.ngeom = 0
    mujoco.mjv_initGeom(scn.geoms[0], int(mujoco.mjtGeom.mjGEOM_SPHERE), np.array([radius, 0, 0]),
                        np.asarray(point, np.float64), np.eye(3).ravel(), np.array([1, 0, 0, 1], np.float32))
    scn.geoms[0].objtype = int(mujoco.mjtObj.mjOBJ_GEOM)
    scn.geoms[0].objid = 0
    scn.geoms[0].segid = 0
    scn.ngeom = 1
    renderer.enable_segmentation_rendering()
    seg = renderer.render()
    renderer.disable_segmentation_rendering()
    ys, xs = np.nonzero(seg[..., 0] == 0)
    return np.array([xs.mean(), ys.mean()]), len(xs)


def test_metaworld_gt_tracks_match_rendered_markers():
    metaworld = pytest.importorskip("metaworld")
    from metaworld.policies import ENV_POLICY_MAP

    bench = metaworld.MT1("reach-v3", seed=0)
    env = bench.train_classes["reach-v3"]()
    env.set_task(bench.train_tasks[0])
    obs, _ = env.reset(seed=0)
    m, d = env.unwrapped.model, env.unwrapped.data
    policy = ENV_POLICY_MAP["reach-v3"]()
    size = 160
    gt = SimGroundTruthTracker(m, "corner", size, size)
    try:
        frames = [gt.observe(d)]
        for _ in range(12):
            obs, *_ = env.step(policy.get_action(obs))
            frames.append(gt.observe(d))
        q = query_grid(size, size)
        res = gt.track(frames, q)
        anchors = gt.anchor(frames[0], q)
        hand_bodies = {m.body(n).id for n in ("hand", "right_hand", "rightpad", "leftpad", "right_l6", "right_l5")}
        on_hand = np.isin(anchors.body, list(hand_bodies))
        b = np.clip(anchors.body, 0, None)
        static = (anchors.body >= 0) & (m.body_weldid[b] == 0) & (m.body_mocapid[b] < 0)  # welded to world
        assert on_hand.sum() >= 3 and static.sum() > 50
        # static world points do not move and stay (mostly) visible
        assert (res.tracks[:, torch.from_numpy(static)] - q[torch.from_numpy(static)]).abs().max() < 1e-3
        # arm points move by several pixels
        moved = (res.tracks[-1] - res.tracks[0]).norm(dim=-1)[torch.from_numpy(on_hand)]
        assert moved.max() > 3.0
        # independent check of projection on a Meta-World camera: a marker sphere drawn by the
        # renderer at the tracked 3D point lands within 1 px of the tracker's pixel
        r = mujoco.Renderer(m, size, size)
        errs = []
        for k in (0, 6, 12):
            mujoco.mj_forward(m, d)
            world = gt.world_points(frames[k], anchors)
            for n in np.nonzero(on_hand)[0][:4]:
                # the camera pose comes from data; it is fixed for 'corner', so the current data works
                c, npx = _marker_alone_centroid(r, d, gt.cam_id, world[n], 0.02)
                assert npx >= 5
                errs.append(np.linalg.norm(c - res.tracks[k, n].numpy()))
        r.close()
        assert max(errs) < 1.0, errs
    finally:
        gt.close()
        env.close()


def test_metaworld_env_tracks_live_in_the_upright_image():
    """MetaWorldEnv (defaults) rotates the corner camera upright; the tracker built from it works in
    that image: the replayed physics state renders what the env had live, the tracker's camera is
    the env's ("sim", "cam_intrinsics"/"cam_extrinsics"), depth/segmentation are rotated like RGB,
    and a point on the hand follows where the env's own camera model puts it."""
    pytest.importorskip("metaworld")
    from jopat_rl.data.collect import collect_trajectory
    from jopat_rl.envs.metaworld import MetaWorldEnv
    from jopat_rl.experts import make_metaworld_expert

    S, T = 96, 15
    env = MetaWorldEnv("reach-v3", seed=0, image_size=S, layout=4, sim_state=True, terminate_on_success=False,
                       max_steps=T)
    gt = SimGroundTruthTracker.from_env(env)
    try:
        assert env.rotate_180 and gt.rotate_180
        traj = collect_trajectory(env, make_metaworld_expert("reach-v3"), seed=0, frames_per_batch=T)
        assert traj.batch_size[0] == T
        sim = traj["sim"]
        frames = [gt.observe_state(s) for s in sim["physics_state"].numpy()]
        # the physics state is all rendering needs: replayed, it renders what the env has live (mid-episode)
        td = env.step(env.reset().set("action", torch.tensor([0.5, -0.5, 0.3, 1.0])))["next"]
        live, replayed = gt.observe(env.mj_data), gt.observe_state(td["sim", "physics_state"].numpy())
        np.testing.assert_array_equal(live.body, replayed.body)
        np.testing.assert_allclose(live.depth, replayed.depth, atol=1e-6)
        # the tracker's camera is the env's camera model
        K, E = sim["cam_intrinsics"].double().numpy(), sim["cam_extrinsics"].double().numpy()
        cam = frames[0].camera
        pts = np.random.default_rng(0).uniform([-0.5, 0.3, 0.0], [0.5, 1.0, 0.5], (20, 3))
        np.testing.assert_allclose(cam.world_to_cv(pts), pts @ E[0, :3, :3].T + E[0, :3, 3], atol=1e-5)
        np.testing.assert_allclose([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], K[0], atol=1e-4)
        # depth and segmentation are rotated like the RGB frame: the red Sawyer is where the body map has the robot
        m = env.mj_model
        robot = np.nonzero(m.body_rootid == m.body_rootid[m.body("hand").id])[0]
        img = traj["pixels"][0].permute(1, 2, 0).numpy().astype(int)
        red = (img[..., 0] > 100) & (img[..., 1] < 70) & (img[..., 2] < 70)
        on_robot = np.isin(frames[0].body, robot)
        assert red.sum() > 200 and on_robot[red].mean() > 0.9, on_robot[red].mean()
        assert on_robot[::-1, ::-1][red].mean() < 0.5  # the unrotated map would not fit

        # a point on the gripper, queried near where the env's camera projects its body at t=0
        def project(t, p):
            pc = E[t, :3, :3] @ p + E[t, :3, 3]
            return (K[t] @ pc)[:2] / pc[2]

        hand = m.body("right_hand").id  # the gripper's largest visible body
        xpos, xquat = sim["body_xpos"].double().numpy(), sim["body_xquat"].double().numpy()
        ys, xs = np.nonzero(frames[0].body == hand)
        assert len(xs) >= 5
        u0 = project(0, xpos[0, hand])
        k = np.argmin(np.hypot(xs - u0[0], ys - u0[1]))
        q = np.array([[xs[k], ys[k]]], np.float32)
        assert np.hypot(*(q[0] - u0)) < 8
        anchors = gt.anchor(frames[0], torch.from_numpy(q))
        assert anchors.body.tolist() == [hand]
        xy0, vis0 = gt.project(frames[0], anchors)  # not the copied query: lift + projection round trip
        np.testing.assert_allclose(xy0, q, atol=1e-3)
        assert vis0.all()
        res = gt.track(frames, torch.from_numpy(q))
        # reference from the env's own outputs: back-project with K, E and the depth, move with the body pose
        z = frames[0].depth[int(q[0, 1]), int(q[0, 0])]
        pc = z * np.linalg.solve(K[0], np.r_[q[0], 1.0])
        p0 = np.linalg.solve(E[0, :3, :3], pc - E[0, :3, 3])

        def rot(t):
            R = np.empty(9)
            mujoco.mju_quat2Mat(R, xquat[t, hand])
            return R.reshape(3, 3)

        local = rot(0).T @ (p0 - xpos[0, hand])
        ref = np.stack([project(t, rot(t) @ local + xpos[t, hand]) for t in range(T)])
        err = np.linalg.norm(res.tracks[:, 0].numpy() - ref, axis=-1)
        assert err.max() < 0.1, err
        assert np.linalg.norm(ref[-1] - ref[0]) > 3  # the hand moved: a constant track cannot pass
        assert res.visibility[:, 0].float().mean() > 0.8
    finally:
        gt.close()
        env.close()

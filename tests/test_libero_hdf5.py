"""LIBERO's HDF5 demos: the reader, the state replay and the exact ground-truth tracks.

Independent references: h5py's own view of the file written here (reader); the frames LIBERO's env
rendered live during the rollout that wrote the file (replay); robosuite's own camera utilities
(``robosuite.utils.camera_utils``: its camera matrix and real depth map) for the tracks, which are
re-derived from depth re-projection as the Meta-World tracker is checked.
The LIBERO tests build a LIBERO env (6-10 s) and render at 224: ``@pytest.mark.slow``.
"""
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from jopat_rl.data.episode import DataError  # noqa: E402
from jopat_rl.data.libero_hdf5 import (  # noqa: E402
    LiberoHDF5Source,
    language_from_bddl,
    read_libero_hdf5,
    write_libero_hdf5,
)
from jopat_rl.tracks.sim_ground_truth import SimGroundTruthTracker  # noqa: E402

try:  # the reader needs h5py (the [libero] extra); the mirrored-image tracker test does not
    import h5py
except ImportError:
    h5py = None
needs_h5py = pytest.mark.skipif(h5py is None, reason="h5py is not installed (pip install h5py, the [libero] extra)")

BDDL = "(define (problem LIBERO_Tabletop_Manipulation)\n  (:domain robosuite)\n  (:language Open the top drawer)\n)"


def _demo(T, seed, size=8, D=5):
    rng = np.random.default_rng(seed)
    return {"actions": rng.normal(size=(T, 7)), "states": rng.normal(size=(T, D)),
            "obs": {"agentview_rgb": rng.integers(0, 255, (T, size, size, 3), dtype=np.uint8),
                    "eye_in_hand_rgb": rng.integers(0, 255, (T, size, size, 3), dtype=np.uint8)}}


# -- reader (no simulator) ------------------------------------------------------------------------
@needs_h5py
def test_reader_reads_what_h5py_wrote(tmp_path, one_thread):
    demos = [_demo(3 + i, i) for i in range(11)]  # demo_10 must come after demo_2
    p = write_libero_hdf5(tmp_path / "t.hdf5", demos, problem_info={"language_instruction": "put the bowl on the plate"},
                          env_args={"bddl_file": "/nowhere/t.bddl"}, bddl_file_content=BDDL)
    f = read_libero_hdf5(p)
    assert f.demos == [f"demo_{i}" for i in range(11)]
    assert f.language == "put the bowl on the plate" and f.bddl == BDDL and f.env_args["bddl_file"] == "/nowhere/t.bddl"
    with h5py.File(p, "r") as h:  # the reference: h5py's raw view, in the robomimic layout
        for i in (2, 10):
            got = f.load_demo(f"demo_{i}")
            np.testing.assert_array_equal(got["actions"], h[f"data/demo_{i}/actions"][()])
            np.testing.assert_array_equal(got["states"], demos[i]["states"])
            np.testing.assert_array_equal(got["obs"]["eye_in_hand_rgb"], h[f"data/demo_{i}/obs/eye_in_hand_rgb"][()])
        assert h["data"].attrs["num_demos"] == 11 and h["data/demo_10"].attrs["num_samples"] == 13
    # the source: ids walk the demos in order, frames come out in the env's upright (180-degree) convention
    src = LiberoHDF5Source(p)
    assert len(src) == 11 and src.tasks == ["put the bowl on the plate"]
    ep = src.load(10)
    assert ep.info["task"] == "put the bowl on the plate" and ep.data["action"].shape == (13, 7)
    raw = demos[10]["obs"]["agentview_rgb"]
    assert torch.equal(ep.data["pixels"], torch.from_numpy(raw[:, ::-1, ::-1].copy()).permute(0, 3, 1, 2))
    assert not torch.equal(ep.data["pixels"], torch.from_numpy(raw).permute(0, 3, 1, 2))


@needs_h5py
def test_language_falls_back_to_the_bddl(tmp_path):
    assert language_from_bddl(BDDL) == "Open the top drawer"
    p = write_libero_hdf5(tmp_path / "t.hdf5", [_demo(2, 0)], problem_info={}, env_args={}, bddl_file_content=BDDL)
    assert read_libero_hdf5(p).language == "Open the top drawer"


@needs_h5py
def test_bad_files_name_the_key(tmp_path):
    p = tmp_path / "bad.hdf5"
    with h5py.File(p, "w") as f:
        f.create_group("data").attrs["env_args"] = "{}"
    with pytest.raises(DataError, match=r"problem_info.*missing"):
        read_libero_hdf5(p)
    demo = _demo(4, 0)
    demo["states"] = demo["states"][:3]
    q = write_libero_hdf5(tmp_path / "short.hdf5", [demo], problem_info={"language_instruction": "x"}, env_args={})
    with pytest.raises(DataError, match=r"demo_0/states has 3 steps, actions have 4"):
        read_libero_hdf5(q).load_demo("demo_0")
    with pytest.raises(DataError, match=r"obs/wrist_rgb is missing"):
        LiberoHDF5Source(q, camera="wrist_rgb").load(0)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_libero_hdf5(tmp_path / "none.hdf5")
    empty = write_libero_hdf5(tmp_path / "empty.hdf5", [], problem_info={"language_instruction": "x"}, env_args={})
    with pytest.raises(DataError, match=r"LIBERO demo files without a data/demo_<i> group: \[.*empty.hdf5'\]"):
        LiberoHDF5Source(empty)


# -- mirrored images (LIBERO's convention) on a small MuJoCo scene ------------------------------------
SCENE = """
<mujoco>
  <visual><global offwidth="128" offheight="128"/><quality offsamples="0"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom type="plane" size="3 3 .1" rgba=".5 .5 .5 1"/>
    <body name="box"><freejoint/>
      <geom type="box" size=".1 .1 .1" rgba=".8 .8 .2 1"/>
      <geom name="marker" type="box" pos=".03 -.02 .101" size=".02 .02 .001" rgba="1 0 0 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_mirrored_image_tracker_follows_the_mirrored_marker(one_thread):
    """flip_x (LIBERO's left-right mirror): tracks, depth and body map live in the mirrored render."""
    m = mujoco.MjModel.from_xml_string(SCENE)
    d = mujoco.MjData(m)
    W = 96
    gt = SimGroundTruthTracker(m, "top", W, W, flip_x=True, flip_y=False)
    r = mujoco.Renderer(m, W, W)
    marker = m.geom("marker").id
    try:
        frames, refs = [], []
        for x, y in ((0.0, 0.0), (0.2, 0.1), (-0.25, 0.2), (2.0, 0.0)):  # the last one leaves the frame
            d.qpos[:3] = (x, y, 0.2)
            mujoco.mj_forward(m, d)
            frames.append(gt.observe(d))
            r.update_scene(d, camera="top")
            r.enable_segmentation_rendering()
            seg = r.render()[:, ::-1]  # the mirrored image
            r.disable_segmentation_rendering()
            ys, xs = np.nonzero((seg[..., 0] == marker) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)))
            refs.append(np.array([xs.mean(), ys.mean()]) if len(xs) else None)
        res = gt.track(frames, torch.tensor(refs[0], dtype=torch.float32)[None])
        err = np.linalg.norm(res.tracks[:3, 0].numpy() - np.stack(refs[:3]), axis=-1)
        assert err.max() < 1.0, err
        assert res.tracks[1, 0, 0] < res.tracks[0, 0, 0] - 5  # +x in the world moves left in the mirror
        assert refs[3] is None and res.tracks[3, 0, 0] < 0  # out of frame (to the left) ...
        assert res.visibility[:, 0].tolist() == [True, True, True, False]  # ... and labelled invisible
        assert gt.rotate_180 is False
        # the depth map is mirrored like the image: the box (nearer) is where the mirrored segmentation has it
        assert frames[1].body[int(refs[1][1]), int(refs[1][0])] == m.body("box").id
        # a camera looking down -z with world axes: the mirrored OpenCV frame is (-x, -y, -z), a reflection
        np.testing.assert_allclose(frames[0].camera.extrinsics()[:3, :3], np.diag([-1.0, -1.0, -1.0]), atol=1e-9)
    finally:
        r.close()
        gt.close()


# -- LIBERO: rollout -> HDF5 -> replay -> tracks ------------------------------------------------------
SUITE, TASK = "libero_spatial", 0


def _scripted_actions(T):
    """Down and forward, then sideways, gripper closing: the gripper sweeps tens of pixels."""
    a = np.zeros((T, 7))
    a[: T // 2, 0], a[: T // 2, 2] = 0.5, -0.5
    a[T // 2:, 1] = 0.6
    a[:, 6] = np.linspace(-1, 1, T)
    return a


@pytest.fixture(scope="module")
def libero_file(tmp_path_factory):
    """A LIBERO HDF5 file written by rolling out libero_spatial task 0 (shipped init state 0) at 224x224."""
    pytest.importorskip("libero")
    from jopat_rl.data.libero_hdf5 import libero_task_metadata, record_libero_demo
    from jopat_rl.envs.libero import make_libero_env

    torch.set_num_threads(1)
    env = make_libero_env(SUITE, TASK, image_size=224, frame_history=0, init_state_mode="fixed", init_state_id=0)
    demo = record_libero_demo(env, _scripted_actions(12))
    path = write_libero_hdf5(tmp_path_factory.mktemp("libero") / "task0_demo.hdf5", [demo],
                             **libero_task_metadata(SUITE, TASK))
    yield env, path, demo
    env.close()


@pytest.mark.slow
@needs_h5py
def test_libero_replay_rerenders_the_recorded_frames_and_tracks_are_exact(libero_file):
    from robosuite.utils import camera_utils

    from jopat_rl.envs.libero import libero_camera, libero_control_env, libero_tracker, replay_states

    env, path, demo = libero_file
    f = read_libero_hdf5(path)
    assert f.demos == ["demo_0"] and "black bowl" in f.language and "(:language" in f.bddl
    states = f.load_demo("demo_0")["states"]
    np.testing.assert_array_equal(states, demo["states"])
    gt = libero_tracker(env)
    try:
        out = replay_states(env, states, observe=gt.observe)
        px, frames = out["pixels"], out["frames"]
        assert px.shape == (12, 3, 224, 224)
        # (b) the replay re-renders the recorded frames, upright (the env's 180-degree rotation of the raw
        # render). Live frames lag the state by one physics substep (robosuite renders after mj_step
        # without mj_forward), so they agree up to a few pixels' edges; a one-step offset does not.
        rec = torch.from_numpy(demo["obs"]["agentview_rgb"][:, ::-1, ::-1].copy()).permute(0, 3, 1, 2)
        diff = (px.int() - rec.int()).abs()
        shifted = (px[6:].int() - rec[5:-1].int()).abs().float().mean()
        stats = (diff.float().mean().item(), (diff > 16).float().mean().item(), shifted.item(),
                 diff[6:].float().mean().item())
        assert stats[0] < 0.5 and stats[1] < 0.01, stats
        assert stats[2] > 2 * stats[3] + 0.5, stats

        # (c) tracks against depth re-projection with robosuite's own camera model and real depth map
        ctrl = libero_control_env(env)
        sim = ctrl.sim
        cam = libero_camera(env)
        assert (cam["flip_x"], cam["flip_y"]) == (True, False) and cam["scene_option"].geomgroup[0] == 0
        H = W = 224
        P = [None] * len(states)
        depth_ref, body_ref, xpos, xmat = [], [], [], []
        geom_body = np.asarray(cam["model"].geom_bodyid)
        for t, s in enumerate(states):
            ctrl.set_init_state(s)
            P[t] = camera_utils.get_camera_transform_matrix(sim, "agentview", H, W)
            _, raw_depth = sim.render(camera_name="agentview", width=W, height=H, depth=True)
            depth_ref.append(camera_utils.get_real_depth_map(sim, raw_depth)[::-1, ::-1])  # raw -> env image
            seg = sim.render(camera_name="agentview", width=W, height=H, segmentation=True)[::-1, ::-1]
            is_geom = (seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (seg[..., 1] >= 0)
            body_ref.append(np.where(is_geom, geom_body[np.clip(seg[..., 1], 0, None)], -1))
            xpos.append(sim.data._data.xpos.copy())
            xmat.append(sim.data._data.xmat.reshape(-1, 3, 3).copy())

        def to_env(t, p):  # robosuite pixel (corner convention, true image) -> the env's mirrored image
            q = P[t] @ np.r_[p, 1.0]
            u, v = q[:2] / q[2] - 0.5
            return np.array([W - 1 - u, v])

        # the depth maps agree (the tracker's renderer vs robosuite's render and linearisation: they differ by
        # ~2 mm of depth-buffer precision, so the re-projection reference below carries that much noise)
        ddiff = np.abs(frames[0].depth - depth_ref[0])
        assert (ddiff < 5e-3).mean() > 0.95, np.quantile(ddiff, [0.5, 0.9, 0.95, 0.99])
        m = cam["model"]
        fingers = [m.body(n).id for n in ("gripper0_leftfinger", "gripper0_rightfinger")]
        ys, xs = np.nonzero(np.isin(frames[0].body, fingers))
        assert len(xs) > 20
        pick = np.random.default_rng(0).choice(len(xs), 6, replace=False)
        q = np.stack([xs[pick], ys[pick]], -1).astype(np.float32)
        res = gt.track(frames, torch.from_numpy(q))
        Pinv = np.linalg.inv(P[0])

        def reference(n, depth):
            """Back-project with robosuite's P and ``depth``, carry with the body pose, project with P."""
            b = frames[0].body[ys[pick[n]], xs[pick[n]]]
            z = depth[ys[pick[n]], xs[pick[n]]]
            u, v = W - 1 - q[n, 0] + 0.5, q[n, 1] + 0.5  # env pixel -> robosuite's true-image corner convention
            p0 = (Pinv @ np.r_[u * z, v * z, z, 1.0])[:3]
            local = xmat[0][b].T @ (p0 - xpos[0][b])
            return np.stack([to_env(t, xmat[t][b] @ local + xpos[t][b]) for t in range(len(states))])

        for n in range(len(q)):
            ref = reference(n, depth_ref[0])  # fully independent: robosuite's depth and camera
            err = np.linalg.norm(res.tracks[:, n].numpy() - ref, axis=-1)
            assert err.max() < 1.0 and np.median(err) < 0.25, (n, err)
            assert np.linalg.norm(ref[-1] - ref[0]) > 10, "the gripper moved: a constant track cannot pass"
            # with the tracker's own depth at the query, robosuite's camera model reproduces the track exactly
            err = np.linalg.norm(res.tracks[:, n].numpy() - reference(n, frames[0].depth), axis=-1)
            assert err.max() < 0.01, (n, err)
        vis = res.visibility.float().mean()
        assert vis > 0.6, vis

        # occlusion labels on a grid over the whole image (table, objects, robot), against robosuite's own
        # depth and segmentation: visible iff in frame, in front, the depth agrees and the same body shows
        gy, gx = np.meshgrid(np.arange(8, H, 16), np.arange(8, W, 16), indexing="ij")
        q = np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)
        res = gt.track(frames, torch.from_numpy(q))
        ref_vis = np.zeros(res.visibility.shape, bool)
        for n, (x0, y0) in enumerate(q.astype(int)):
            b = body_ref[0][y0, x0]
            z = depth_ref[0][y0, x0]
            p0 = (Pinv @ np.r_[(W - 1 - x0 + 0.5) * z, (y0 + 0.5) * z, z, 1.0])[:3]
            static = b < 0 or b == 0  # background / world: fixed in the world
            local = p0 if static else xmat[0][b].T @ (p0 - xpos[0][b])
            for t in range(len(states)):
                pw = local if static else xmat[t][b] @ local + xpos[t][b]
                zc = (P[t] @ np.r_[pw, 1.0])[2]
                x, y = to_env(t, pw)
                ix, iy = int(np.rint(x)), int(np.rint(y))
                if zc <= 0 or not (0 <= ix < W and 0 <= iy < H):
                    continue
                ref_vis[t, n] = (body_ref[t][iy, ix] == b) and abs(depth_ref[t][iy, ix] - zc) <= 0.01 + 0.02 * zc
        got = res.visibility.numpy()
        agree, hidden = (got == ref_vis).mean(), int((~ref_vis[1:]).sum())
        recall = (~got[~ref_vis]).mean()  # "always visible" would score 0 here
        assert hidden >= 10, "the moving arm hides some grid points: the labels are tested"
        assert agree > 0.98 and recall > 0.8, (agree, hidden, recall)
    finally:
        gt.close()
        env.reset()


@pytest.mark.slow
@needs_h5py
def test_libero_replay_with_model_file_reproduces_the_demo_scene_after_another_seed(tmp_path, one_thread):
    """LIBERO's fixtures have no joints: each reset places them from numpy's global RNG and the flattened
    states cannot move them back. The demo's ``model_file`` XML (robosuite's playback) restores them.
    References: the recorded states replayed in the recording env's own scene (before any other reset);
    the XML replay in that same scene (seed 0), which the seed-1 XML replay must equal bitwise; and, looser,
    the live frames of the recording (one physics substep behind their states). The XML stores poses to
    ~6 significant digits (body positions move by <= 5e-7 m), so the XML scene and the original one
    differ by 1 grey level at a few edge pixels; the fixtures' move without the XML is far larger."""
    pytest.importorskip("libero")
    from jopat_rl.data.libero_hdf5 import libero_task_metadata, record_libero_demo
    from jopat_rl.envs.libero import libero_reset_from_xml, make_libero_env, replay_states

    S, T = 64, 6
    env = make_libero_env(SUITE, TASK, image_size=S, frame_history=0, init_state_mode="fixed", init_state_id=0)
    try:
        np.random.seed(0)  # the fixtures' placement of the recording
        demo = record_libero_demo(env, _scripted_actions(T))
        assert "<mujoco" in demo["model_file"] and "wooden_cabinet" in demo["model_file"]
        ref = replay_states(env, demo["states"])["pixels"]  # the recording's scene
        ref_xml = replay_states(env, demo["states"], model_xml=demo["model_file"])["pixels"]  # same, from its XML
        live = torch.from_numpy(demo["obs"]["agentview_rgb"][:, ::-1, ::-1].copy()).permute(0, 3, 1, 2)
        path = write_libero_hdf5(tmp_path / "seed0.hdf5", [demo], **libero_task_metadata(SUITE, TASK))
        bare = write_libero_hdf5(tmp_path / "bare.hdf5", [{k: v for k, v in demo.items() if k != "model_file"}],
                                 **libero_task_metadata(SUITE, TASK))
        got = read_libero_hdf5(path).load_demo("demo_0")
        assert got["model_file"] == demo["model_file"] and "model_file" not in read_libero_hdf5(bare).load_demo("demo_0")

        np.random.seed(1)  # another placement
        env.reset()
        control = replay_states(env, got["states"])["pixels"]
        n_control = int((control != ref).sum())
        assert n_control > 100 and (control.int() - ref.int()).abs().max() > 16, n_control  # fixtures moved
        replayed = replay_states(env, got["states"], model_xml=got["model_file"])["pixels"]
        assert torch.equal(replayed, ref_xml)  # bitwise, whatever seed the env was reset with
        n_xml = int((replayed != ref).sum())
        assert (replayed.int() - ref.int()).abs().max() <= 1 and n_xml < n_control / 20, (n_xml, n_control)
        d_live = (replayed.int() - live.int()).abs()
        d_ctrl = (control.int() - live.int()).abs()
        assert (d_live > 16).float().mean() < (d_ctrl > 16).float().mean(), (d_live.float().mean(), d_ctrl.float().mean())
        print(f"seed-1 replay vs the seed-0 recording scene: {n_control} of {ref.numel()} values differ without "
              f"model_file, {n_xml} (by 1 grey level) with it, 0 vs the seed-0 XML replay; "
              f"vs the live frames: mean |diff| {d_live.float().mean():.3f} with, "
              f"{d_ctrl.float().mean():.3f} without")

        # the source replays each demo in its own scene (and rebinds the tracker to the rebuilt model)
        np.random.seed(1)
        src = LiberoHDF5Source(path, replay=True, env=env)
        ep = src.load(0)
        assert torch.equal(ep.data["pixels"], ref_xml) and len(ep.track_frames) == T
        np.random.seed(1)
        src_bare = LiberoHDF5Source(bare, replay=True, env=env)
        assert int((src_bare.load(0).data["pixels"] != ref).sum()) > 100
        src.close()
        src_bare.close()
        libero_reset_from_xml(env, got["model_file"])  # a second XML reset of the same env works too
        assert torch.equal(replay_states(env, got["states"])["pixels"], ref_xml)
    finally:
        env.close()


@pytest.mark.slow
@needs_h5py
def test_libero_hdf5_whole_chain_trains_and_evaluates_with_the_task(tmp_path, one_thread):
    """What must be shown (3): a LIBERO HDF5 file written here -> state replay -> ground-truth tracks ->
    cached latents -> 5 training steps of the tiny preset with task conditioning -> one LIBERO evaluation
    episode whose policy input carries the task (frames 64x64, tens of steps)."""
    pytest.importorskip("libero")
    from types import SimpleNamespace

    from jopat_rl import JOPATConfig
    from jopat_rl import keys as K
    from jopat_rl.data.buffers import FrameStore, samples_from_source, window_buffer
    from jopat_rl.data.latent_cache import attach_latent_cache
    from jopat_rl.data.libero_hdf5 import libero_task_metadata, record_libero_demo
    from jopat_rl.data.track_cache import TrackCache, extract_tracks
    from jopat_rl.data.windows import WindowSpec
    from jopat_rl.envs.libero import make_libero_env
    from jopat_rl.evaluation import evaluate
    from jopat_rl.training.trainer import TrainConfig, train
    from recipes.common import builders

    S, T = 64, 24
    env = make_libero_env(SUITE, TASK, image_size=S, frame_history=0, init_state_mode="fixed", init_state_id=0)
    try:
        path = write_libero_hdf5(tmp_path / "task0_demo.hdf5", [record_libero_demo(env, _scripted_actions(T))],
                                 **libero_task_metadata(SUITE, TASK))
        src = LiberoHDF5Source(path, replay=True, env=env)
        task = src.tasks[0]
        assert task == read_libero_hdf5(path).problem_info["language_instruction"]
        cfg = JOPATConfig.tiny().replace(action_dim=7, task_conditioning="embedding", task_names=(task,))
        spec = WindowSpec.from_config(cfg)
        tracker = src.default_tracker()
        assert isinstance(tracker, SimGroundTruthTracker) and (tracker.flip_x, tracker.flip_y) == (True, False)
        ep = src.load(0)
        assert ep.data["pixels"].shape == (T, 3, S, S) and ep.info["task"] == task and len(ep.track_frames) == T
        stats = extract_tracks(src, tmp_path / "tracks", spec=spec, grid_size=cfg.track_grid[0], progress=False)
        assert stats["computed"] == 1
        cache = TrackCache(tmp_path / "tracks")
        windows = cache.read(0)["windows"]
        vis = windows[K.VISIBILITY]
        assert 0.2 < vis.float().mean() < 1.0, "exact tracks carry occlusion / out-of-frame labels"
        store = FrameStore(T, scratch_dir=tmp_path / "frames")
        samples = samples_from_source(src, cache, store, spec, action_dim=7, task_index=0)
        assert (samples[K.TASK_INDEX] == 0).all()
        demo = window_buffer(samples, store, scratch_dir=tmp_path / "demo", batch_size=4)
        data = SimpleNamespace(demo=demo, video=None, store=store, info={})
        attach_latent_cache(data, cfg, tmp_path / "latents", enabled=True, progress=False)
        assert data.info["latent_cache"]["computed_shards"] >= 1
        batch = demo.sample()
        assert "future_latent" in batch.keys() and "future_pixels" not in batch.keys()
        assert (batch[K.TASK_INDEX] == 0).all()

        model = builders.make_model(cfg, demo_actions=ep.data[K.ACTION])
        res = train(model, demo.sample, TrainConfig(steps=5, warmup_steps=1, ckpt_every=0), tmp_path / "run",
                    progress=False)
        assert len(res.history) == 5 and all(np.isfinite(float(h["loss"])) for h in res.history), list(res.history)
    finally:
        env.close()

    seen = []

    def factory(seed=None):
        # config=cfg: the env emits its task's task_index in cfg.task_names (the HDF5's language instruction)
        return make_libero_env(SUITE, TASK, image_size=S, frame_history=cfg.obs_history, init_state_mode="fixed",
                               max_steps=12, config=cfg)

    policy = builders.make_policy(model)

    def spying_policy(tensordict):  # torchrl calls a policy whose argument is named tensordict with the tensordict
        seen.append(tensordict.get(K.TASK_INDEX).clone())
        return policy(tensordict)

    report = evaluate(spying_policy, factory, episodes=1, seeds=(0,), parallel=False, fault_tolerant=False,
                      frames_per_batch=12)
    assert seen and all((s == 0).all() for s in seen), "the policy saw the task index of the HDF5's task"
    assert report is not None


@needs_h5py
def test_docstring_examples_run(tmp_path, monkeypatch):
    import doctest

    import jopat_rl.data.libero_hdf5 as mod
    import jopat_rl.tracks.sim_ground_truth as gt_mod

    monkeypatch.chdir(tmp_path)
    for m in (mod, gt_mod):
        res = doctest.testmod(m, optionflags=doctest.ELLIPSIS)
        assert res.attempted > 0 and res.failed == 0, (m.__name__, res)


# -- proprioception and several cameras (no simulator) -------------------------------------------------------
def _unit_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[0] = [0.0, 0.0, 0.0, 1.0]  # the identity: a zero axis-angle
    q[1, 3] = -abs(q[1, 3])  # w < 0: an angle above pi, whose sign must survive
    return q


def test_axis_angle_inverts_robosuite_quat2axisangle():
    """The reference is robosuite's own ``quat2axisangle``, which LIBERO's ``create_dataset.py`` stores as
    ``ee_states``: the quaternion comes back exactly, its sign included."""
    transform_utils = pytest.importorskip("robosuite.utils.transform_utils")
    from jopat_rl.data.libero_hdf5 import axisangle_to_quat

    q = _unit_quats(64)
    aa = np.stack([transform_utils.quat2axisangle(x.copy()) for x in q])
    np.testing.assert_allclose(axisangle_to_quat(aa), q, atol=1e-9)
    assert not np.allclose(axisangle_to_quat(aa)[1], -q[1], atol=1e-3)  # not only up to sign


def _proprio_demo(T, seed, size=8, robot_states=True):
    """A demo with both cameras and the proprioception of LIBERO's create_dataset.py (ee_states through
    robosuite's quat2axisangle), and, like regenerated files, robot_states (gripper, position, quaternion)."""
    transform_utils = pytest.importorskip("robosuite.utils.transform_utils")
    rng = np.random.default_rng(seed)
    pos, quat, grip = rng.normal(size=(T, 3)), _unit_quats(T, seed), rng.uniform(-0.04, 0.04, (T, 2))
    demo = _demo(T, seed, size)
    demo["obs"]["eye_in_hand_rgb"] = np.full((T, size, size, 3), 7, np.uint8)  # a distinct wrist view
    demo["obs"]["ee_states"] = np.hstack([pos, np.stack([transform_utils.quat2axisangle(x.copy()) for x in quat])])
    demo["obs"]["gripper_states"] = grip
    if robot_states:
        demo["robot_states"] = np.hstack([grip, pos, quat])
    return demo, np.hstack([pos, quat, grip]).astype(np.float32)  # the env's state layout


@needs_h5py
def test_state_and_two_cameras_come_out_in_the_env_layout(tmp_path):
    demo, want = _proprio_demo(6, 1)
    old, _ = _proprio_demo(6, 1, robot_states=False)  # LIBERO's own files: ee_states + gripper_states only
    info = {"problem_info": {"language_instruction": "open the drawer"}, "env_args": {"bddl_file": "x.bddl"}}
    src = LiberoHDF5Source(write_libero_hdf5(tmp_path / "a.hdf5", [demo], **info),
                           camera=["agentview_rgb", "eye_in_hand_rgb"], state=True)
    ep = src.load(0)
    torch.testing.assert_close(ep.data["state"], torch.from_numpy(want))
    assert src.state_dim == 9 and src.action_dim == 7 and src.num_frames(0) == 6
    assert ep.data["views"].shape == (6, 2, 3, 8, 8) and torch.equal(ep.data["views"][:, 0], ep.data["pixels"])
    assert (ep.data["views"][:, 1] == 7).all() and not (ep.data["views"][:, 0] == 7).all()
    ep_old = LiberoHDF5Source(write_libero_hdf5(tmp_path / "b.hdf5", [old], **info), state=True).load(0)
    torch.testing.assert_close(ep_old.data["state"], torch.from_numpy(want), atol=1e-6, rtol=0)
    assert "state" not in LiberoHDF5Source(tmp_path / "a.hdf5").load(0).data.keys()
    # demos_per_task keeps each file's first demos, in demo-number order
    three = write_libero_hdf5(tmp_path / "three.hdf5", [_demo(3 + i, i) for i in range(3)], **info)
    two = LiberoHDF5Source([three, tmp_path / "a.hdf5"], demos_per_task=1)
    assert two.index == [(0, "demo_0"), (1, "demo_0")] and two.load(0).data["action"].shape[0] == 3
    with pytest.raises(ValueError, match=r"demos_per_task=2: these files have fewer demos: \{'.*a.hdf5': 1\}"):
        LiberoHDF5Source([three, tmp_path / "a.hdf5"], demos_per_task=2)
    # bad input names the key
    bare = write_libero_hdf5(tmp_path / "c.hdf5", [_demo(4, 2)], **info)
    with pytest.raises(DataError, match=r"state=True needs robot_states or obs/ee_states \+ obs/gripper_states; "
                                        r"obs/ee_states is missing"):
        LiberoHDF5Source(bare, state=True).load(0)
    with pytest.raises(ValueError, match=r"replay=True renders one camera"):
        LiberoHDF5Source(bare, camera=["agentview_rgb", "eye_in_hand_rgb"], replay=True)


@needs_h5py
def test_the_finetune_recipe_trains_on_libero_files_with_two_cameras_state_and_tasks(tmp_path, one_thread):
    """``data.kind=libero_hdf5`` (docs/data.md): two task files in a suite folder, both cameras and the state;
    the batches hold each file's frames, state and task index, and the recipe trains."""
    from hydra import compose, initialize_config_dir

    from jopat_rl import keys as K
    from jopat_rl.modules import JOPATWorldModel
    from recipes.common import stages
    from recipes.finetune import main as ft

    root = Path(__file__).resolve().parents[1]
    tasks = ["open the drawer", "close the drawer"]
    states = {}
    for i, task in enumerate(tasks):
        demo, states[task] = _proprio_demo(24, 10 + i, size=16)
        write_libero_hdf5(tmp_path / "suite" / f"task{i}_demo.hdf5", [demo],
                          problem_info={"language_instruction": task}, env_args={"bddl_file": "x.bddl"})
    overrides = libero_hdf5_overrides(tmp_path / "suite") + [
        f"run_dir={tmp_path}/run", f"work_dir={tmp_path}/cache", "device=cpu", "progress=false", "+model.depth=1",
        "finetune.steps=2", "finetune.batch_size=4", "finetune.warmup_steps=1", "finetune.ckpt_every=0",
        "finetune.log_every=1", "eval.episodes=0"]
    with initialize_config_dir(config_dir=str(root / "recipes" / "finetune"), version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    res = ft.run(cfg)
    assert res["steps"] == 2 and np.isfinite(res["final_loss"])
    model = JOPATWorldModel.load(res["model_ema"])
    assert (model.cfg.num_views, model.cfg.state_dim, model.cfg.action_dim) == (2, 9, 7)
    assert sorted(model.cfg.task_names) == sorted(tasks) and model.cfg.task_conditioning != "none"

    data = stages.make_data(cfg, batch_size=8, progress=False)
    assert data.info["kind"] == "libero_hdf5" and data.info["cameras"] == ["agentview_rgb", "eye_in_hand_rgb"]
    b = data.demo.sample()
    assert b[K.PIXELS_HISTORY].shape[1:3] == (2, 2) and b[K.STATE].shape == (8, 9)
    names = data.info["task_names"]
    for s, ti in zip(b[K.STATE], b[K.TASK_INDEX]):
        rows = torch.from_numpy(states[names[int(ti)]])
        assert (rows - s).abs().sum(-1).min() < 1e-5, "each window's state is a row of its own task's file"


def libero_hdf5_overrides(folder):
    """The command of docs/data.md ("LIBERO HDF5 demos through the recipes"), as Hydra overrides."""
    return ["data.kind=libero_hdf5", f"+data.files={folder}", "+data.camera_key=[agentview_rgb,eye_in_hand_rgb]",
            "+data.state=true", "+model.num_views=2", "+model.state_dim=9"]


def test_docs_show_the_libero_hdf5_command():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "data.md").read_text()
    for o in libero_hdf5_overrides("/path/to/libero_spatial"):
        assert o in doc, f"docs/data.md lacks the override {o!r}"


@pytest.mark.slow
@needs_h5py
def test_recorded_state_is_the_env_state_of_the_same_rollout(libero_file, one_thread):
    """The reference is torchrl's ``LiberoEnv`` itself: the ``state`` it emits while replaying the demo's actions
    from the same fixed init state equals the state the source reads back from the file."""
    from torchrl.envs.utils import step_mdp

    env, path, demo = libero_file
    got = LiberoHDF5Source(path, state=True).load(0).data["state"]
    td = env.reset()
    seen = [td["state"].clone()]
    for a in demo["actions"][:-1]:
        td["action"] = torch.as_tensor(a, dtype=torch.float32)
        td = step_mdp(env.step(td))
        seen.append(td["state"].clone())
    torch.testing.assert_close(got, torch.stack(seen).float(), atol=1e-4, rtol=0)
    assert (got[-1] - got[0]).abs().max() > 1e-2, "the scripted actions move the arm: the states are not constant"


@needs_h5py
def test_libero_hdf5_data_refuses_a_model_that_disagrees_with_the_files(tmp_path):
    from jopat_rl import JOPATConfig
    from recipes.common import builders
    from recipes.common.recipe_config import RecipeConfigError

    demo, _ = _proprio_demo(6, 3)
    path = write_libero_hdf5(tmp_path / "suite" / "t.hdf5", [demo], problem_info={"language_instruction": "x"},
                             env_args={"bddl_file": "x.bddl"})
    two = {"files": str(path), "camera_key": ["agentview_rgb", "eye_in_hand_rgb"]}
    cases = [
        (two, JOPATConfig.tiny(), None, r"model.num_views=1, but data.camera_key gives 2 camera\(s\) "
                                        r"\['agentview_rgb', 'eye_in_hand_rgb'\]: pass \+model.num_views=2"),
        ({"files": str(path)}, JOPATConfig.tiny(state_dim=9), None, r"model.state_dim=9, but the LIBERO data gives "
                                                                    r"0-d states: pass \+data.state=true"),
        ({"files": str(path)}, JOPATConfig.tiny(), 4, r"model.action_dim=4, but the LIBERO files have 7-d actions"),
        ({"files": str(tmp_path / "none")}, JOPATConfig.tiny(), None,
         r"LIBERO demo file or folder .*none does not exist"),
    ]
    for d, model_cfg, action_dim, match in cases:
        with pytest.raises((RecipeConfigError, FileNotFoundError), match=match):
            builders.make_folder_data("libero_hdf5", d, model_cfg, tmp_path / "work", 2, action_free=False,
                                      progress=False, action_dim=action_dim)


@needs_h5py
def test_track_cache_command_fills_the_folder_the_libero_hdf5_recipe_reads(tmp_path, one_thread, capsys):
    """``--source libero_hdf5:DIR --work-dir`` (docs/data.md) extracts ahead of time into the folder that
    ``data.kind=libero_hdf5`` with the same files, cameras and size reads: the recipe then extracts nothing."""
    from jopat_rl import JOPATConfig
    from jopat_rl.data import track_cache
    from recipes.common.builders import make_folder_data

    for i in range(2):
        demo, _ = _proprio_demo(24, 20 + i, size=16)
        write_libero_hdf5(tmp_path / "suite" / f"task{i}_demo.hdf5", [demo],
                          problem_info={"language_instruction": f"task {i}"}, env_args={"bddl_file": "x.bddl"})
    cams = ["agentview_rgb", "eye_in_hand_rgb"]
    work = tmp_path / "work"
    stats = track_cache.main(["--source", f"libero_hdf5:{tmp_path / 'suite'}", "--work-dir", str(work), "--size",
                              "64", "--preset", "tiny", "--camera-key", *cams, "--no-progress"])
    assert stats["computed"] == 2
    printed = capsys.readouterr().out.split("track cache: ")[1].split("\n")[0]
    assert [str(f) for f in (work / "tracks").iterdir()] == [printed]
    calls, real = [], track_cache.extract_tracks
    try:
        track_cache.extract_tracks = lambda *a, **kw: calls.append(real(*a, **kw)) or calls[-1]
        make_folder_data("libero_hdf5", {"files": str(tmp_path / "suite"), "camera_key": cams, "state": True},
                         JOPATConfig.tiny(num_views=2, state_dim=9), work, 2, action_free=False, progress=False)
    finally:
        track_cache.extract_tracks = real
    assert calls and calls[0]["computed"] == 0 and calls[0]["cached"] == 2, calls
    assert [str(f) for f in (work / "tracks").iterdir()] == [printed]


@pytest.mark.slow
@needs_h5py
def test_libero_hdf5_recipe_data_with_replay_uses_exact_simulator_tracks(libero_file, tmp_path, one_thread):
    """``data.replay=true``: the recipe's data re-renders the demo at the model's size and caches the
    simulator's ground-truth tracks (its cache key names that tracker and the replay)."""
    import json

    from jopat_rl import JOPATConfig
    from jopat_rl import keys as K
    from recipes.common.builders import make_folder_data

    _, path, demo = libero_file
    data = make_folder_data("libero_hdf5", {"files": str(path), "replay": True, "state": True},
                            JOPATConfig.tiny(state_dim=9), tmp_path / "work", 2, action_free=False, progress=False)
    (folder,) = (tmp_path / "work" / "tracks").iterdir()
    key = json.loads((folder / "cache_key.json").read_text())
    assert key["source"]["replay"] is True and key["source"]["image_size"] == 64
    assert key["tracker"]["class"].endswith(".SimGroundTruthTracker"), key["tracker"]
    b = data.demo.sample()
    assert b[K.PIXELS_HISTORY].shape[-2:] == (64, 64) and b[K.STATE].shape == (2, 9)
    assert data.info["windows"] > 0 and data.info["state_dim"] == 9

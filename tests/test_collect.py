import os

os.environ.setdefault("MUJOCO_GL", "egl")

from functools import partial  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from jopat_rl.data.collect import collect_demos  # noqa: E402
from jopat_rl.envs.metaworld import make_metaworld_env  # noqa: E402
from jopat_rl.envs.so101 import make_so101_env  # noqa: E402
from jopat_rl.experts import make_metaworld_expert, make_so101_expert  # noqa: E402


def _load(root, repo_id):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root)


def _episode_seeds(ds):
    seeds = np.asarray(ds.hf_dataset.with_format(None)["episode_seed"]).reshape(-1)
    eps = np.asarray(ds.hf_dataset.with_format(None)["episode_index"]).reshape(-1)
    return [int(seeds[eps == e][0]) for e in np.unique(eps)]


def test_so101_demos_reload_offline_in_lerobot(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = tmp_path / "so101"
    summary = collect_demos(partial(make_so101_env, image_size=48), make_so101_expert(), root, num_episodes=2,
                            task_description="pick the cube and place it on the goal", fps=10, progress=False)
    assert summary.saved == 2
    ds = _load(root, "local/so101")
    assert ds.num_episodes == 2 and ds.fps == 10
    item = ds[0]
    assert item["observation.images.main"].shape == (3, 48, 48)
    assert item["observation.state"].shape == (14,) and item["action"].shape == (4,)
    assert item["task"] == "pick the cube and place it on the goal"
    last = ds[len(ds) - 1]
    assert bool(last["next.success"])  # successful-only: every episode ends in success


def test_resume_after_interruption_without_duplicates(tmp_path):
    root = tmp_path / "reach"
    factory = partial(make_metaworld_env, "reach-v3", pixels=False)
    expert = make_metaworld_expert("reach-v3")
    calls = {"n": 0}

    def flaky(td):  # dies in the middle of the third episode
        calls["n"] += 1
        if calls["n"] == 130:
            raise KeyboardInterrupt
        return expert(td)

    # pixels=False has no image; still a valid LeRobot dataset of state/action
    with pytest.raises(KeyboardInterrupt):
        collect_demos(factory, flaky, root, num_episodes=4, progress=False)
    ds = _load(root, "local/reach")
    n_before = ds.num_episodes
    assert 1 <= n_before < 4
    summary = collect_demos(factory, expert, root, num_episodes=4, progress=False)
    assert summary.saved == 4 - n_before
    ds = _load(root, "local/reach")
    seeds = _episode_seeds(ds)
    assert ds.num_episodes == 4 and len(set(seeds)) == 4, seeds
    # nothing left to do: a third call writes nothing
    assert collect_demos(factory, expert, root, num_episodes=4, progress=False).saved == 0


def test_failed_episodes_are_dropped_unless_asked(tmp_path):
    factory = partial(make_metaworld_env, "push-v3", pixels=False, max_steps=5)  # too short to succeed
    s = collect_demos(factory, make_metaworld_expert("push-v3"), tmp_path / "a", num_episodes=1, max_attempts=2,
                      progress=False)
    assert s.saved == 0 and s.failed == 2
    s = collect_demos(factory, make_metaworld_expert("push-v3"), tmp_path / "b", num_episodes=2,
                      successful_only=False, progress=False)
    assert s.saved == 2 and _load(tmp_path / "b", "local/b").num_frames == 10


def test_sim_state_for_ground_truth_tracks(tmp_path):
    factory = partial(make_metaworld_env, "reach-v3", image_size=32, sim_state=True)
    collect_demos(factory, make_metaworld_expert("reach-v3"), tmp_path / "gt", num_episodes=1, keep_sim_state=True,
                  fps=80, progress=False)
    ds = _load(tmp_path / "gt", "local/gt")
    item = ds[3]
    nbody = item["observation.sim.body_xpos"].shape[0]
    assert item["observation.sim.body_xquat"].shape == (nbody, 4)
    assert item["observation.sim.cam_intrinsics"].shape == (3, 3)
    assert item["observation.sim.cam_extrinsics"].shape == (4, 4)
    quat_norm = item["observation.sim.body_xquat"].norm(dim=-1)
    assert np.allclose(quat_norm.numpy(), 1.0, atol=1e-4)
    # the physics state is stored as float64 (lerobot's __getitem__ hands it out as float32; the
    # column itself is exact), so the ground-truth tracker can replay it
    assert ds.features["observation.sim.physics_state"]["dtype"] == "float64"
    phys = np.asarray(ds.hf_dataset.with_format(None)[3]["observation.sim.physics_state"])
    assert phys.dtype == np.float64
    np.testing.assert_allclose(item["observation.sim.physics_state"].numpy(), phys, rtol=1e-6)
    env = factory()
    try:
        from jopat_rl.tracks.sim_ground_truth import get_physics_state, set_physics_state

        set_physics_state(env.mj_model, env.mj_data, phys)
        np.testing.assert_array_equal(get_physics_state(env.mj_model, env.mj_data), phys)
    finally:
        env.close()
    with pytest.raises(ValueError, match="sim_state=True"):
        collect_demos(partial(make_metaworld_env, "reach-v3", pixels=False), make_metaworld_expert("reach-v3"),
                      tmp_path / "x", num_episodes=1, keep_sim_state=True, progress=False)


def test_collect_trajectory_is_reproducible_with_a_noisy_expert():
    """The collection core re-seeds the env and the expert's action noise: same seed, same trajectory."""
    from jopat_rl.data.collect import collect_trajectory

    env = make_metaworld_env("push-v3", pixels=False, max_steps=8)
    expert = make_metaworld_expert("push-v3", noise=0.3)
    try:
        a, b, c = (collect_trajectory(env, expert, seed=s, frames_per_batch=8) for s in (4, 4, 5))
    finally:
        env.close()
    assert a.batch_size[0] == 8 and torch.equal(a["action"], b["action"]) and torch.equal(a["state"], b["state"])
    assert not torch.equal(a["action"], c["action"])

"""The data builder (:func:`jopat_rl.data.make_train_data` through the recipes' ``stages.make_data``) gives the
data the code before it gave: the same windows, buffers (order and content), statistics and random draws.

The pinned digests were computed on the code before the data builder was introduced (the recipes'
hand-written data path), with this file's ``_digest`` on the same inputs; a change to any window, frame,
statistic, to the buffers' order or to the torch RNG the data path consumes changes them.
"""
import hashlib
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

pytestmark = pytest.mark.usefixtures("one_thread")


def _hash(t: torch.Tensor) -> str:
    return hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest()[:16]


def _td_hash(td) -> str:
    h = hashlib.sha256()
    for k in sorted(td.keys(include_nested=True, leaves_only=True), key=str):
        t = td.get(k)
        h.update(f"{k}{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _digest(data) -> dict:
    """Storage and one seeded sample of each buffer, the frame store, the normaliser statistics."""
    out = {}
    for name in ("demo", "video"):
        rb = getattr(data, name)
        if rb is None:
            out[name] = None
            continue
        out[name] = _td_hash(rb.storage[:len(rb.storage)])
        torch.manual_seed(0)
        out[name + "_sample"] = _td_hash(rb.sample().exclude("index"))
    out["frames"] = _td_hash(data.store.storage[:data.store.size])
    out["actions"] = None if data.demo_actions is None else _hash(data.demo_actions)
    out["states"] = None if data.demo_states is None else _hash(data.demo_states)
    return out


def _cfg(recipe, overrides, name="smoke"):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / recipe), version_base=None):
        return compose(config_name=name, overrides=overrides)


def test_quickstart_smoke_data_is_unchanged(tmp_path):
    """Meta-World: 2 demos of the target task and 1 action-free video of reach-v3, 30 steps each."""
    from recipes.common import stages

    cfg = _cfg("quickstart", [f"run_dir={tmp_path}/run", f"work_dir={tmp_path}/cache"])
    torch.manual_seed(123)
    data = stages.make_data(cfg, batch_size=2, progress=False)
    rng = _hash(torch.get_rng_state())
    assert _digest(data) == {"demo": "5b96771a19294497", "demo_sample": "1e51df9ab733eb51",
                             "video": "1fd49fb4b28311be", "video_sample": "5d2a1bf8f559ecab",
                             "frames": "81b4082d730f03d8", "actions": "3f92e78f80b27787", "states": None}
    assert rng == "b04f168bb97ae5f0"  # the torch RNG the data path consumes
    assert (data.info["demo_windows"], data.info["video_windows"]) == (58, 29)
    assert (data.action_dim, data.state_dim, data.task_names) == (4, 0, None)
    assert stages.model_config(cfg, data).action_dim == 4


def test_libero_and_video_folder_data_are_unchanged(tmp_path):
    """LIBERO files (two tasks, two cameras, the state) and a folder of videos (action-free, LK tracks)."""
    pytest.importorskip("h5py")
    import test_libero_hdf5 as tl
    import test_sources as ts

    from jopat_rl import JOPATConfig
    from jopat_rl.data.libero_hdf5 import write_libero_hdf5
    from recipes.common.builders import make_folder_data

    for i, task in enumerate(["open the drawer", "close the drawer"]):
        demo, _ = tl._proprio_demo(24, 10 + i, size=16)
        write_libero_hdf5(tmp_path / "suite" / f"task{i}_demo.hdf5", [demo], problem_info={"language_instruction": task},
                          env_args={"bddl_file": "x.bddl"})
    torch.manual_seed(123)
    d = {"files": str(tmp_path / "suite"), "camera_key": ["agentview_rgb", "eye_in_hand_rgb"], "state": True}
    data = make_folder_data("libero_hdf5", d, JOPATConfig.tiny(num_views=2, state_dim=9, image_size=16),
                            tmp_path / "w", 4, action_free=False, progress=False)
    assert _digest(data) == {"demo": "1f27e6b1574ae4e2", "demo_sample": "1885e7bcb7e1d9c5", "video": None,
                             "frames": "53b3205550d5f178", "actions": "6cd06b750594a50a", "states": "6d129344ea188531"}
    assert _hash(torch.get_rng_state()) == "afcd2ff7a153fbc4"  # torch.manual_seed(123)'s: no draw
    assert data.info == {"kind": "libero_hdf5", "windows": 46, "frames": 96, "action_dim": 7, "episodes": 2,
                         "cameras": ["agentview_rgb", "eye_in_hand_rgb"], "state_dim": 9,
                         "tasks": ["close the drawer", "open the drawer"],
                         "task_names": ["open the drawer", "close the drawer"]}
    assert (data.action_dim, data.state_dim, data.task_names) == (7, 9, ["open the drawer", "close the drawer"])

    (tmp_path / "vids").mkdir()
    for i in range(2):
        ts._write_video(tmp_path / "vids" / f"clip{i}.mp4", T=40, fps=30, size=(48, 40))
    torch.manual_seed(123)
    data = make_folder_data("video_folder", {"folder": str(tmp_path / "vids"), "fps": 15},
                            JOPATConfig.tiny(image_size=32), tmp_path / "w", 4, action_free=True, progress=False,
                            action_dim=4)
    assert _digest(data) == {"demo": None, "video": "fc84d792e6eccc49", "video_sample": "c504ed4996509294",
                             "frames": "1da070ae9fc9b26f", "actions": None, "states": None}
    assert _hash(torch.get_rng_state()) == "afcd2ff7a153fbc4"
    assert data.info == {"kind": "video_folder", "windows": 38, "frames": 40, "action_dim": 4, "episodes": 2}
    assert (data.action_dim, data.state_dim, data.task_names) == (4, 0, None)


def test_every_source_follows_the_episode_source_interface():
    """One interface: ``tasks``, ``action_dim`` and ``state_dim`` are properties on every source, never methods."""
    from jopat_rl.data import (
        EpisodeListSource,
        EpisodeSource,
        LeRobotSource,
        MemoSource,
        MetaWorldExpertSource,
        VideoFolderSource,
    )
    from jopat_rl.data.libero_hdf5 import LiberoHDF5Source

    for cls in (EpisodeListSource, LeRobotSource, MemoSource, MetaWorldExpertSource, VideoFolderSource,
                LiberoHDF5Source):
        assert issubclass(cls, EpisodeSource), cls
        for name in ("tasks", "action_dim", "state_dim"):
            assert isinstance(getattr(cls, name), property), (cls, name)
        for name in ("episode_ids", "load", "default_tracker", "num_frames", "episode_task", "task_index_map", "close"):
            assert callable(getattr(cls, name)), (cls, name)


def test_task_index_map_names_the_missing_tasks():
    from tensordict import TensorDict

    from jopat_rl.data import EpisodeListSource

    class TwoTasks(EpisodeListSource):
        tasks = property(lambda self: ["a", "b"])

        def episode_task(self, e):
            return "ab"[e]

    ep = TensorDict({"pixels": torch.zeros(3, 3, 4, 4, dtype=torch.uint8)}, [3])
    src = TwoTasks([ep, ep])
    assert src.task_index_map(["b", "a"]) == {0: 1, 1: 0}
    with pytest.raises(ValueError, match=r"model.task_names \['a'\] lacks the tasks \['b'\] of the source; its tasks "
                                         r"are \['a', 'b'\]"):
        src.task_index_map(["a"])


def test_latent_cache_sweeper_keeps_a_live_writers_temp(tmp_path):
    """The latent cache's temps are ``.tmp-<pid>-<hex>-<name>``: a live writer's stays, a dead one's goes."""
    import os

    from jopat_rl.data.latent_cache import LatentCache

    cache = LatentCache(tmp_path)
    tmp_path.mkdir(exist_ok=True)
    live, dead = tmp_path / f".tmp-{os.getppid()}-1a2b3c4d-x.memmap", tmp_path / ".tmp-999999999-1a2b3c4d-x.memmap"
    live.write_text(""), dead.write_text("")
    assert cache.clean_stale() == 1 and live.exists() and not dead.exists()


def test_docstring_examples_run():
    import doctest

    import jopat_rl.atomic
    import jopat_rl.data.builder
    import jopat_rl.data.source
    import jopat_rl.hashing

    for mod in (jopat_rl.data.builder, jopat_rl.data.source, jopat_rl.atomic, jopat_rl.hashing):
        res = doctest.testmod(mod)
        assert res.attempted > 0 and res.failed == 0, mod.__name__

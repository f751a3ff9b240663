"""Latent cache: resume after kill -9, equality with on-the-fly encoding, invalidation, the loss's use.

The references are independent of the cache: the encoder called directly on the frames (and the
world model's own ``encode_future`` on the frames a sampled window points at), and an
uninterrupted build for the resumed one.
"""
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

import jopat_rl
import jopat_rl.data.latent_cache as lc
from jopat_rl import JOPATConfig
from jopat_rl.data.buffers import FrameStore, samples_from_source, window_buffer
from jopat_rl.data.latent_cache import (
    LatentCache,
    attach_latent_cache,
    build_latent_cache,
    encoder_identity,
    latent_cache_enabled,
)
from jopat_rl.data.sources import EpisodeListSource
from jopat_rl.data.windows import WindowSpec
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.modules.latent_encoder import PooledPixelLatentEncoder, SDXLVAELatentEncoder
from jopat_rl.objectives import JOPATLoss

REPO = Path(jopat_rl.__file__).resolve().parents[1]


def _frames(n=40, size=32, seed=0):
    return torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def _vae_folder(root, seed=0, scaling_factor=0.13025, channels=(8, 16)):
    """A small random diffusers AutoencoderKL saved in the real folder layout (config.json + safetensors)."""
    from diffusers import AutoencoderKL

    torch.manual_seed(seed)
    vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=channels,
                        down_block_types=("DownEncoderBlock2D",) * len(channels),
                        up_block_types=("UpDecoderBlock2D",) * len(channels), layers_per_block=1,
                        norm_num_groups=4, sample_size=64, scaling_factor=scaling_factor)
    path = Path(root) / f"vae_s{seed}_f{scaling_factor}_{'-'.join(map(str, channels))}"
    vae.save_pretrained(path)
    return str(path)


_CHILD = """
import sys, torch
torch.set_num_threads(1)
from jopat_rl.data.latent_cache import build_latent_cache
from jopat_rl.modules.latent_encoder import PooledPixelLatentEncoder
frames = torch.randint(0, 256, (40, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
build_latent_cache(frames, PooledPixelLatentEncoder(8), sys.argv[1], shard_size=4, batch_size=2,
                   progress=False, delay_s=0.4)
print("finished")
"""


def _manifest(root):
    found = list(Path(root).glob("*/manifest.json"))
    if not found:
        return None
    try:
        return json.loads(found[0].read_text())
    except (json.JSONDecodeError, FileNotFoundError):  # never partial (atomic), but may vanish
        return None


def test_resumes_after_kill9_without_recomputing(tmp_path, one_thread, monkeypatch):
    root = tmp_path / "cache"
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, str(script), str(root)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 90
    try:
        while time.time() < deadline:
            m = _manifest(root)
            if m is not None and len(m["done"]) >= 3:
                break
            assert proc.poll() is None, f"child exited early: {proc.communicate()}"
            time.sleep(0.05)
        else:
            pytest.fail("the child finished no 3 shards in 90 s")
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    m = _manifest(root)
    assert not m["complete"] and 3 <= len(m["done"]) < 10, m["done"]
    done = set(m["done"])

    encoded = []
    real_encode = lc._encode
    monkeypatch.setattr(lc, "_encode", lambda enc, x, *a: encoded.append(len(x)) or real_encode(enc, x, *a))
    frames, enc = _frames(), PooledPixelLatentEncoder(8)
    resumed = build_latent_cache(frames, enc, root, shard_size=4, batch_size=2, progress=False)
    assert resumed.stats["cached_shards"] == len(done)
    assert resumed.stats["computed_shards"] == 10 - len(done)
    assert sum(encoded) == 4 * (10 - len(done))  # the finished shards' frames were not encoded again
    assert not list(resumed.folder.glob(".tmp-*")) and not list(resumed.folder.glob("shard_*"))

    monkeypatch.setattr(lc, "_encode", real_encode)
    fresh = build_latent_cache(frames, enc, tmp_path / "fresh", shard_size=4, batch_size=2, progress=False)
    assert fresh.folder.name == resumed.folder.name
    assert torch.equal(resumed.latents[:], fresh.latents[:])
    assert torch.equal(fresh.latents[:], enc(frames))

    again = build_latent_cache(frames, enc, root, shard_size=4, progress=False)  # complete: nothing to do
    assert again.stats["computed_shards"] == 0


def _tiny_data(cfg, tmp):
    """Two episodes in a FrameStore, windows of ``cfg`` in a replay buffer (index mode)."""
    g = torch.Generator().manual_seed(1)
    s = cfg.image_size
    eps = [TensorDict({"pixels": torch.randint(0, 256, (T, 3, s, s), dtype=torch.uint8, generator=g),
                       "action": torch.randn(T, cfg.action_dim, generator=g)}, [T]) for T in (24, 21)]
    store = FrameStore(100, Path(tmp) / "frames")
    samples = samples_from_source(EpisodeListSource(eps), None, store, WindowSpec.from_config(cfg),
                                  action_dim=cfg.action_dim)

    class Data:
        pass

    data = Data()
    data.store, data.video, data.info = store, None, {}
    data.demo = window_buffer(samples, store, Path(tmp) / "rb", batch_size=8, seed=0)
    return data, samples


@pytest.mark.parametrize("encoder", ["pooled_pixels", "sdxl_vae"])
def test_buffer_latents_equal_on_the_fly_encoding(encoder, tmp_path, one_thread):
    extra = {}
    if encoder == "sdxl_vae":  # the random VAE halves the resolution: 64x64 -> 4x32x32
        extra = dict(latent_encoder="sdxl_vae", latent_encoder_path=_vae_folder(tmp_path), latent_downsample=2)
    cfg = JOPATConfig.tiny(**extra)
    model = JOPATWorldModel(cfg)
    data, samples = _tiny_data(cfg, tmp_path)
    attach_latent_cache(data, cfg, tmp_path / "latents", enabled=True, shard_size=8, batch_size=5, progress=False)
    assert data.info["latent_cache"]["computed_shards"] >= 2
    batch = data.demo.sample()
    assert "future_pixels" not in batch.keys() and "future_pixels_index" not in batch.keys()
    future = data.store[samples["future_pixels_index"][batch["index"]]]  # the frames the windows point at
    expected = model.encode_future(future)
    assert batch["future_latent"].shape == expected.shape == (8, 2, 4, cfg.latent_size, cfg.latent_size)
    torch.testing.assert_close(batch["future_latent"], expected, atol=1e-5, rtol=0)
    # and the loss takes them as they are (no track cache here: any tracks will do)
    batch["tracks"] = torch.rand(8, cfg.track_horizon, cfg.num_track_points, 2) * cfg.image_size
    batch["visibility"] = torch.ones(8, cfg.track_horizon, cfg.num_track_points, dtype=torch.bool)
    out = JOPATLoss(model)(batch)
    assert torch.isfinite(out["loss_latent"])


def test_direct_build_equals_encoder_in_one_call(tmp_path, one_thread):
    enc = SDXLVAELatentEncoder(_vae_folder(tmp_path))
    frames = _frames(11, 32)
    cache = build_latent_cache(frames, enc, tmp_path / "c", shard_size=4, batch_size=3, progress=False)
    torch.testing.assert_close(cache.latents[:], enc(frames), atol=1e-5, rtol=0)
    index = torch.tensor([5, 1, 1, 9])
    sub = build_latent_cache(frames, enc, tmp_path / "c", index=index, progress=False)
    assert sub.folder != cache.folder  # other frames, other key
    torch.testing.assert_close(sub.latents[:], enc(frames[index]), atol=1e-5, rtol=0)


def test_changed_encoder_or_frames_invalidate(tmp_path, one_thread):
    frames = _frames(12, 32)
    root = tmp_path / "c"
    vae = SDXLVAELatentEncoder(_vae_folder(tmp_path, seed=0))
    base = build_latent_cache(frames, vae, root, shard_size=8, progress=False)
    assert base.stats["computed_shards"] == 2
    same = build_latent_cache(frames, SDXLVAELatentEncoder(_vae_folder(tmp_path, seed=0)), root, shard_size=8,
                              progress=False)
    assert same.folder == base.folder and same.stats["computed_shards"] == 0  # equal weights: reused

    changed = {
        "other weights": (frames, SDXLVAELatentEncoder(_vae_folder(tmp_path, seed=1))),
        "other config": (frames, SDXLVAELatentEncoder(_vae_folder(tmp_path, seed=0, channels=(8, 24)))),
        "other frames": (frames.clone().index_put_((torch.tensor([3]),), torch.zeros(3, 32, 32, dtype=torch.uint8)),
                         vae),
    }
    folders = {base.folder}
    for what, (fr, enc) in changed.items():
        c = build_latent_cache(fr, enc, root, shard_size=8, progress=False)
        assert c.folder not in folders and c.stats["computed_shards"] == 2, what
        folders.add(c.folder)
        torch.testing.assert_close(c.latents[:], enc(fr), atol=1e-5, rtol=0, msg=what)  # fresh, not stale
    # a weight changed in memory (same class, same config) is a different encoder too
    with torch.no_grad():
        next(vae.parameters()).add_(1e-3)
    assert build_latent_cache(frames, vae, root, shard_size=8, progress=False).folder not in folders
    # the weight-free stand-in is keyed by class + downsample
    a, b = PooledPixelLatentEncoder(8), PooledPixelLatentEncoder(4)
    assert encoder_identity(a)["config"] == {"downsample": 8}
    ca = build_latent_cache(frames, a, root, progress=False)
    cb = build_latent_cache(frames, b, root, progress=False)
    assert ca.folder != cb.folder and ca.latents.shape[-1] == 4 and cb.latents.shape[-1] == 8
    assert build_latent_cache(frames, a, root, dtype=torch.bfloat16, progress=False).folder != ca.folder


def test_loss_with_future_latent_never_calls_the_encoder(one_thread):
    from jopat_rl.data.synthetic import make_synthetic_batch

    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    batch = make_synthetic_batch(cfg, 3, seed=0)
    latent = model.encode_future(batch["future_pixels"])
    torch.manual_seed(0)
    ref = JOPATLoss(model)(batch)

    def refuse(*a, **k):
        raise AssertionError("the target encoder was called although future_latent is present")

    model.target_encoder.forward = refuse
    cached = batch.exclude("future_pixels").set("future_latent", latent)
    torch.manual_seed(0)
    out = JOPATLoss(model)(cached)
    for k in ref.keys():
        torch.testing.assert_close(out[k], ref[k], atol=1e-6, rtol=0)
    torch.manual_seed(0)
    JOPATLoss(model)(batch.clone().set("future_latent", latent))  # both keys: the cached latent wins
    with pytest.raises(AssertionError, match="target encoder was called"):
        JOPATLoss(model)(batch)  # the on-the-fly path (for augmentation) does call it


def test_switch_and_bad_input(tmp_path):
    assert latent_cache_enabled("auto", JOPATConfig.tiny()) is False  # weight-free stand-in: on the fly
    assert latent_cache_enabled("auto", JOPATConfig.tiny(latent_encoder="sdxl_vae", latent_encoder_path="/x"))
    assert latent_cache_enabled(True, JOPATConfig.tiny()) and not latent_cache_enabled(False, JOPATConfig.tiny())
    with pytest.raises(ValueError, match="data.latent_cache: expected true, false or 'auto', got 'yes'"):
        latent_cache_enabled("yes", JOPATConfig.tiny())
    with pytest.raises(ValueError, match="never float16"):
        build_latent_cache(_frames(2), PooledPixelLatentEncoder(8), tmp_path, dtype=torch.float16)
    with pytest.raises(ValueError, match=r"frames: expected uint8 \[n, 3, H, W\] from frames\[index\], got "
                                         r"torch.float32 \[2, 3, 8, 8\]"):
        build_latent_cache(torch.zeros(2, 3, 8, 8), PooledPixelLatentEncoder(8), tmp_path)
    with pytest.raises(FileNotFoundError, match="incomplete"):
        _ = LatentCache(tempfile.mkdtemp()).latents


def test_recipe_make_data_serves_cached_latents(tmp_path, one_thread):
    """``stages.make_data`` with ``data.latent_cache=true``: the buffers give ``future_latent`` equal to
    the model's own encoding of the frames, and a second build reuses the cache."""
    import numpy as np
    from omegaconf import OmegaConf

    from jopat_rl.data.video import encode_video
    from recipes.common import stages

    rng = np.random.default_rng(0)
    (tmp_path / "videos").mkdir()
    for i in range(2):
        base = rng.integers(0, 255, (96, 96, 3)).astype(np.uint8)
        encode_video(tmp_path / "videos" / f"v{i}.mp4", np.stack([base[t:t + 64, t:t + 64] for t in range(22)]),
                     fps=10)
    cfg = OmegaConf.create({"data": {"kind": "video_folder", "folder": str(tmp_path / "videos"), "fps": None,
                                     "latent_cache": True},
                            "model": {"preset": "tiny", "action_dim": 4}, "work_dir": str(tmp_path / "work")})
    data = stages.make_data(cfg, demos=False, batch_size=4, progress=False)
    assert data.info["latent_cache"]["computed_shards"] == 1
    batch = data.video.sample()
    assert "future_pixels" not in batch.keys()
    model = JOPATWorldModel(stages.data_shapes(cfg))
    storage = data.video.storage
    future = data.store[storage[batch["index"]]["future_pixels_index"]]
    torch.testing.assert_close(batch["future_latent"], model.encode_future(future), atol=1e-5, rtol=0)
    again = stages.make_data(cfg, demos=False, batch_size=4, progress=False)
    assert again.info["latent_cache"]["computed_shards"] == 0
    assert again.info["latent_cache"]["folder"] == data.info["latent_cache"]["folder"]
    cfg.data.latent_cache = False  # the switch: on-the-fly encoding of future_pixels (augmentation)
    assert "future_pixels" in stages.make_data(cfg, demos=False, batch_size=4, progress=False).video.sample().keys()


def test_docstring_examples_run():
    import doctest

    for mod in (lc, __import__("jopat_rl.data.buffers", fromlist=["x"])):
        res = doctest.testmod(mod)
        assert res.attempted > 0 and res.failed == 0, mod.__name__


def test_restart_ignores_torn_files_of_a_dead_writer(tmp_path, one_thread, monkeypatch):
    """What a kill can leave at any instant: a temp file of a dead pid, and a published shard that the
    manifest does not list yet (killed between the rename and the manifest update). Neither is trusted."""
    frames, enc = _frames(12, 32), PooledPixelLatentEncoder(8)
    real_publish, calls = lc._publish, []

    def crash_on_third(t, path):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt("killed")
        real_publish(t, path)

    monkeypatch.setattr(lc, "_publish", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        build_latent_cache(frames, enc, tmp_path, shard_size=2, progress=False)
    monkeypatch.setattr(lc, "_publish", real_publish)
    folder = next(tmp_path.glob("PooledPixelLatentEncoder-*"))
    cache = LatentCache(folder)
    assert cache.done_shards() == {0, 1} and not cache.is_complete
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    torn = folder / f".tmp-{int(dead.stdout)}-deadbeef-shard_00002.memmap"
    torn.write_bytes(b"\0" * 10)
    cache.shard_path(2).write_bytes(b"\1" * (2 * 4 * 4 * 4 * 4))  # published, but not in the manifest
    again = build_latent_cache(frames, enc, tmp_path, shard_size=2, progress=False)
    assert again.folder == folder and again.stats["cached_shards"] == 2 and again.stats["computed_shards"] == 4
    assert not torn.exists()
    torch.testing.assert_close(again.latents[:], enc(frames), atol=0, rtol=0)

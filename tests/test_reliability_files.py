"""Hostile files: nothing jopat-rl reads from disk runs code (planted pickles are refused before loading)."""
import shutil
import tempfile

import pytest
import torch
from tensordict import NonTensorData, TensorDict

from jopat_rl import JOPATConfig
from jopat_rl.data.buffers import FrameStore, samples_from_source
from jopat_rl.data.sources import EpisodeListSource
from jopat_rl.data.track_cache import TrackCache, extract_tracks, merge_caches
from jopat_rl.data.windows import WindowSpec

SPEC = WindowSpec.from_config(JOPATConfig.tiny())


class _Payload:
    """Unpickling this creates ``marker``: the proof that a load ran code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _episodes():
    g = torch.Generator().manual_seed(0)
    return [TensorDict({"pixels": torch.randint(0, 255, (6, 3, 32, 32), dtype=torch.uint8, generator=g),
                        "action": torch.zeros(6, 4)}, [6])]


def _cache(root):
    extract_tracks(EpisodeListSource(_episodes()), root, spec=SPEC, grid_size=5, progress=False)
    return TrackCache(root)


def _plant_pickle(cache, marker, episode=0):
    """Rewrite ``cache``'s entry with an extra non-tensor field that tensordict stores pickled."""
    entry = cache.entry(episode)
    td = TensorDict.load_memmap(entry).to_tensordict()
    td["note"] = NonTensorData(_Payload(marker))
    shutil.rmtree(entry)
    td.memmap(prefix=entry)
    assert (entry / "note" / "other.pickle").is_file()


def _plant_stray_pickle(cache, marker, episode=0):
    """A top-level ``other.pickle`` beside the tensors (tensordict's non-tensor store of a folder)."""
    import pickle
    (cache.entry(episode) / "other.pickle").write_bytes(pickle.dumps({"x": _Payload(marker)}))


PLANTS = [_plant_pickle, _plant_stray_pickle]


@pytest.fixture
def marker(tmp_path):
    return tmp_path / "ran-code"


@pytest.mark.parametrize("plant", PLANTS)
def test_track_cache_read_refuses_planted_pickle(tmp_path, marker, plant):
    cache = _cache(tmp_path / "c")
    plant(cache, marker)
    with pytest.raises(ValueError, match="pickle") as err:
        cache.read(0)
    assert str(cache.entry(0)) in str(err.value) and "nothing was loaded" in str(err.value)
    assert not marker.exists()


@pytest.mark.parametrize("plant", PLANTS)
def test_samples_from_source_refuses_planted_pickle(tmp_path, marker, plant):
    cache = _cache(tmp_path / "c")
    plant(cache, marker)
    store = FrameStore(100, tempfile.mkdtemp(dir=tmp_path))
    with pytest.raises(ValueError, match="pickle"):
        samples_from_source(EpisodeListSource(_episodes()), cache, store, SPEC, action_dim=4)
    assert not marker.exists()


@pytest.mark.parametrize("dst_has_entry", [True, False])
def test_merge_caches_refuses_planted_pickle(tmp_path, marker, dst_has_entry):
    src = _cache(tmp_path / "src")
    _plant_pickle(src, marker)
    dst = _cache(tmp_path / "dst") if dst_has_entry else TrackCache(tmp_path / "dst")
    with pytest.raises(ValueError, match="pickle"):
        merge_caches(dst.root, src.root)
    assert not marker.exists()
    assert dst.episodes() == ([0] if dst_has_entry else [])  # nothing planted was copied in


def test_track_cache_refuses_tensorclass_and_truncated_leaf(tmp_path):
    import json
    cache = _cache(tmp_path / "c")
    meta_path = cache.entry(0) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "_tensorclass_type": "os.system"}))
    with pytest.raises(ValueError, match="os.system"):
        cache.read(0)
    meta_path.write_text(json.dumps(meta))
    cache.read(0)  # the untouched entry still reads
    leaf = cache.entry(0) / "num_frames.memmap"
    leaf.write_bytes(leaf.read_bytes()[:3])
    with pytest.raises(ValueError, match=r"num_frames.memmap should hold 8 bytes .* found 3 bytes"):
        cache.read(0)


def test_valid_track_cache_reads_the_same(tmp_path):
    cache = _cache(tmp_path / "c")
    a = cache.read(0)
    b = TensorDict.load_memmap(cache.entry(0))
    assert (a == b).all() and set(a.keys(True, True)) == set(b.keys(True, True))


def _latent_cache(root):
    from jopat_rl.data.latent_cache import build_latent_cache
    from jopat_rl.modules.latent_encoder import PooledPixelLatentEncoder

    frames = torch.randint(0, 256, (10, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    return build_latent_cache(frames, PooledPixelLatentEncoder(8), root, shard_size=4, progress=False), frames


def test_latent_cache_refuses_a_manifest_larger_than_its_file(tmp_path):
    from jopat_rl.data.latent_cache import LatentCache

    cache, _ = _latent_cache(tmp_path)
    size = cache.latents_path.stat().st_size
    m = cache.manifest()
    cache.write_manifest({**m, "num_frames": 10**9})
    with pytest.raises(ValueError, match=rf"latents.memmap: expected 256000000000 bytes .* found {size} bytes"):
        _ = LatentCache(cache.folder).latents
    assert cache.latents_path.stat().st_size == size  # not grown to the manifest's claim
    with pytest.raises(ValueError, match=r"num_frames=1000000000 does not match this build's"):
        _latent_cache(tmp_path)
    cache.write_manifest({**m, "latent_shape": [4, "x", 4]})
    with pytest.raises(ValueError, match=r"latent_shape=\[4, 'x', 4\]; expected ints >= 1"):
        _ = LatentCache(cache.folder).latents


def test_latent_cache_refuses_a_truncated_latents_file(tmp_path):
    cache, frames = _latent_cache(tmp_path)
    full = cache.latents_path.read_bytes()
    cache.latents_path.write_bytes(full[:len(full) // 2])
    with pytest.raises(ValueError, match=rf"expected {len(full)} bytes \(float32 \[10, 4, 4, 4\]\), found {len(full) // 2}"):
        _ = cache.latents
    assert cache.latents_path.stat().st_size == len(full) // 2  # not silently grown back with zero rows
    cache.latents_path.write_bytes(full)
    assert torch.equal(cache.latents[:], _latent_cache(tmp_path)[0].latents[:])  # the intact file reads as before


# --- every reader of a file this process did not write, fed a planted pickle ------------------------
def _planted(path, marker):
    import pickle

    path.write_bytes(pickle.dumps({"state_dict": _Payload(marker)}))


def _read_checkpoint(tmp_path, marker):
    from jopat_rl.checkpoint_io import read_checkpoint

    torch.save({"x": _Payload(marker)}, tmp_path / "ckpt.pt")
    read_checkpoint(tmp_path / "ckpt.pt")


def _model_save_file(tmp_path, marker):
    from jopat_rl.modules import JOPATWorldModel

    torch.save({"config": JOPATConfig.tiny(depth=1).to_dict(), "state_dict": _Payload(marker)}, tmp_path / "m.pt")
    JOPATWorldModel.load(tmp_path / "m.pt")


def _model_directory(file_name):
    def read(tmp_path, marker):
        from jopat_rl.modules import JOPATWorldModel

        d = tmp_path / "model"
        JOPATWorldModel(JOPATConfig.tiny(depth=1)).save_pretrained(d)
        _planted(d / file_name, marker)
        JOPATWorldModel.from_pretrained(d)
    read.__name__ = f"model_directory_{file_name}"
    return read


def _latent_cache_file(file_name):
    def read(tmp_path, marker):
        from jopat_rl.data.latent_cache import LatentCache

        cache, _ = _latent_cache(tmp_path)
        _planted(cache.folder / file_name, marker)
        _ = LatentCache(cache.folder).latents
    read.__name__ = f"latent_cache_{file_name}"
    return read


def _track_cache_entry(tmp_path, marker):
    cache = _cache(tmp_path / "c")
    _plant_pickle(cache, marker)
    cache.read(0)


READERS = [_read_checkpoint, _model_save_file, _model_directory("config.json"), _model_directory("model.safetensors"),
           _latent_cache_file("manifest.json"), _latent_cache_file("latents.memmap"), _track_cache_entry]


@pytest.mark.parametrize("reader", READERS, ids=lambda r: r.__name__.strip("_"))
def test_every_reader_refuses_a_planted_pickle_by_name(tmp_path, marker, reader):
    with pytest.raises(ValueError) as err:
        reader(tmp_path, marker)
    assert not marker.exists(), "the planted pickle ran code"
    assert "nothing was loaded" in str(err.value) or "expected" in str(err.value), err.value
    assert str(tmp_path) in str(err.value), f"the error must name the file: {err.value}"


def test_episode_log_skips_a_planted_pickle_without_running_it(tmp_path, marker):
    from jopat_rl.evaluation.episode_log import EpisodeLog

    log = EpisodeLog(tmp_path / "episodes.jsonl", run="a")
    _planted(log.path, marker)
    assert log.read(all_runs=True) == [] and not marker.exists()
    log.append({"key": "k", "success": True})
    assert log.finished() == {"k": {"run": "a", "key": "k", "success": True}}

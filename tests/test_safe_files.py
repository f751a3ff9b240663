"""No file jopat-rl loads can run code: a pickle named like a checkpoint is refused by every public load path
(and provably would have run code), ``save_pretrained`` directories hold JSON + safetensors only and round-trip
to identical samples, training checkpoints load with ``weights_only=True`` and restore the RNGs exactly, and a
frozen encoder that changed after saving is refused."""

from __future__ import annotations

import json
import os
import pickle
import random
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from jopat_rl import JOPATConfig
from jopat_rl.checkpoint_io import UnsafeCheckpointError
from jopat_rl.checkpoint_io import main as checkpoint_io_main
from jopat_rl.model_directory import FrozenEncoderMismatch
from jopat_rl.modules import JOPATWorldModel, make_jopat_policy
from jopat_rl.training import CheckpointManager, load_world_model
from jopat_rl.training.checkpoint import init_from_checkpoint
from jopat_rl.training.seeding import get_rng_state


class _CreatesMarker:
    """Unpickling this calls ``open(marker, "w")``: the file appearing proves code ran."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _tiny(**kw):
    return JOPATConfig.tiny(depth=1, **kw)


def _evil_checkpoint(path: Path, marker: Path, raw: bool = False) -> Path:
    """A file named like a checkpoint whose ``model`` entry runs code when unpickled."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"step": 5, "config": _tiny().to_dict(), "model": _CreatesMarker(marker), "state_dict": {},
               "rng": get_rng_state(), "extra": {}}
    if raw:
        with open(path, "wb") as f:
            pickle.dump(payload, f)
    else:
        torch.save(payload, path)
    return path


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")  # torch's note on the raw pickle it refuses
@pytest.mark.parametrize("raw", [False, True], ids=["torch.save", "raw-pickle"])
def test_a_pickle_that_runs_code_is_refused_by_every_load_path(tmp_path, raw):
    from jopat_rl.training.trainer import TrainConfig, train
    from recipes.common.builders import make_model as recipe_make_model
    from recipes.common.builders import make_synthetic_sampler
    from recipes.evaluate.utils import make_model as eval_make_model

    # the reference: unpickling such a file really creates the marker
    probe = _evil_checkpoint(tmp_path / "probe.pt", tmp_path / "probe_marker", raw)
    with open(probe, "rb") as f:
        pickle.load(f) if raw else torch.load(f, weights_only=False)
    assert (tmp_path / "probe_marker").exists()

    marker = tmp_path / "marker"
    run_dir = tmp_path / "run"
    ckpt = _evil_checkpoint(run_dir / "checkpoints" / "ckpt_00000005.pt", marker, raw)
    refused = r"refused: it holds .*could run code; nothing was loaded.*python -m jopat_rl.checkpoint_io convert"
    cfg = _tiny()
    loaders = {
        "JOPATWorldModel.load": lambda: JOPATWorldModel.load(ckpt),
        "load_world_model": lambda: load_world_model(ckpt),
        "CheckpointManager.load": lambda: CheckpointManager(ckpt.parent).load(model=JOPATWorldModel(cfg)),
        "train(resume=True)": lambda: train(JOPATWorldModel(cfg), make_synthetic_sampler(cfg, 2, 2),
                                            TrainConfig(steps=6, batch_size=2), run_dir, progress=False),
        "init_from_checkpoint": lambda: init_from_checkpoint(JOPATWorldModel(cfg), ckpt),
        "finetune init_from": lambda: recipe_make_model(cfg, init_from=ckpt),
        "evaluate make_model": lambda: eval_make_model(OmegaConf.create({"checkpoint": str(ckpt), "use_ema": True,
                                                                         "device": "cpu"})),
        "make_jopat_policy": lambda: make_jopat_policy(str(ckpt)),
    }
    for name, load in loaders.items():
        with pytest.raises(UnsafeCheckpointError, match=refused):
            load()
        assert not marker.exists(), f"{name} ran the pickle's code"

    # a model directory whose files are that pickle: JSON and safetensors readers refuse it too
    for victim in ("config.json", "model.safetensors"):
        d = tmp_path / f"dir_{victim}"
        JOPATWorldModel(cfg).save_pretrained(d)
        shutil.copy(ckpt, d / victim)
        match = r"is not JSON" if victim == "config.json" else r"truncated or changed"
        with pytest.raises(ValueError, match=match):
            JOPATWorldModel.from_pretrained(d)
        meta = json.loads((d / "config.json").read_text()) if victim == "model.safetensors" else None
        if meta:  # without the recorded checksum the safetensors reader itself refuses the pickle
            meta["weights"].pop("sha256")
            (d / "config.json").write_text(json.dumps(meta))
            with pytest.raises(ValueError, match=r"model.safetensors is not a readable safetensors file"):
                load_world_model(d)
        assert not marker.exists()


def _frames(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8, generator=g)


def test_save_pretrained_round_trips_to_identical_samples_and_holds_no_pickle(tmp_path):
    torch.manual_seed(0)
    model = JOPATWorldModel(_tiny()).eval()
    model.action_norm.set_stats(-2 * torch.ones(4), 3 * torch.ones(4))  # normaliser statistics travel too
    d = tmp_path / "model_ema"
    model.save_pretrained(d)
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "model.safetensors"]
    assert not list(tmp_path.glob(".*.tmp")), "the temp folder of the atomic publish is gone"
    for f in d.iterdir():
        head = f.read_bytes()[:4]
        assert not head.startswith(b"PK\x03\x04") and head[:1] != b"\x80", f"{f.name} looks like torch.save/pickle"
    meta = json.loads((d / "config.json").read_text())
    assert JOPATConfig.from_dict(meta["config"]) == model.cfg
    from safetensors import safe_open

    with safe_open(str(d / "model.safetensors"), "pt") as f:
        keys = set(f.keys())
    assert keys == set(model.trainable_state_dict()) and not any(k.startswith("target_encoder.") for k in keys)

    loaded = JOPATWorldModel.from_pretrained(d).eval()
    a = model.predict(_frames(), generator=torch.Generator().manual_seed(3))
    b = loaded.predict(_frames(), generator=torch.Generator().manual_seed(3))
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    # the other entry points read the same directory
    for other in (load_world_model(d), JOPATWorldModel.load(d), make_jopat_policy(d).actor.world_model):
        c = other.predict(_frames(), generator=torch.Generator().manual_seed(3))
        assert all(torch.equal(a[k], c[k]) for k in a)
    fresh = JOPATWorldModel(_tiny())
    rep = init_from_checkpoint(fresh, d)
    assert len(rep.loaded) == len(model.trainable_state_dict())
    assert torch.equal(fresh.action_norm.scale, model.action_norm.scale)


def test_a_truncated_or_interrupted_model_directory_is_refused_or_absent(tmp_path, monkeypatch):
    d = tmp_path / "m"
    JOPATWorldModel(_tiny()).save_pretrained(d)
    w = d / "model.safetensors"
    w.write_bytes(w.read_bytes()[: w.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"model.safetensors .* is not the file config.json records.*truncated"):
        JOPATWorldModel.from_pretrained(d)
    # a writer killed half-way: the old directory stays as it was, no half directory appears
    import safetensors.torch

    def dies(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"half")
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(safetensors.torch, "save_file", dies)
    good = tmp_path / "good"
    with pytest.raises(KeyboardInterrupt):
        JOPATWorldModel(_tiny()).save_pretrained(good)
    assert not good.exists() and not list(tmp_path.glob(".good.*"))
    before = sorted((p.name, p.read_bytes()) for p in d.iterdir())
    with pytest.raises(KeyboardInterrupt):
        JOPATWorldModel(_tiny()).save_pretrained(d)
    assert sorted((p.name, p.read_bytes()) for p in d.iterdir()) == before


def _vae_folder(path: Path, seed: int) -> str:
    """A small random diffusers AutoencoderKL in the real SDXL VAE folder layout (8x downsampling)."""
    from diffusers import AutoencoderKL

    torch.manual_seed(seed)
    AutoencoderKL(block_out_channels=(8, 8, 8, 8), norm_num_groups=4, layers_per_block=1,
                  down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
                  latent_channels=4, scaling_factor=0.13025).save_pretrained(path)
    return str(path)


def test_a_frozen_encoder_changed_after_saving_is_refused(tmp_path):
    vae = _vae_folder(tmp_path / "vae", seed=0)
    cfg = _tiny(latent_encoder="sdxl_vae", latent_encoder_path=vae)
    model = JOPATWorldModel(cfg)
    d = tmp_path / "model"
    model.save_pretrained(d)
    meta = json.loads((d / "config.json").read_text())
    assert meta["frozen"]["target_encoder"]["latent_encoder_path"] == vae
    assert not any(k.startswith("target_encoder.") for k in _safetensors_keys(d)), "the VAE is not copied"
    # the same weights in another folder load (identity is the checksum, not the path)
    copy = shutil.copytree(vae, tmp_path / "vae_copy")
    assert JOPATWorldModel.from_pretrained(d, latent_encoder_path=str(copy)).cfg.latent_encoder_path == str(copy)
    # the VAE folder is replaced by other weights after saving
    shutil.rmtree(vae)
    _vae_folder(Path(vae), seed=1)
    with pytest.raises(FrozenEncoderMismatch, match=r"frozen target encoder .* sha256 .* saved with .*point "
                                                    r"latent_encoder_path at the encoder it was saved with"):
        JOPATWorldModel.from_pretrained(d)
    with pytest.raises(FrozenEncoderMismatch):
        init_from_checkpoint(JOPATWorldModel(cfg), d)


def _safetensors_keys(d: Path) -> set[str]:
    from safetensors import safe_open

    with safe_open(str(d / "model.safetensors"), "pt") as f:
        return set(f.keys())


def _draws():
    return random.random(), random.gauss(0, 1), np.random.randn(3).tolist(), torch.rand(3).tolist()


def test_training_checkpoints_load_weights_only_and_restore_the_rngs_exactly(tmp_path):
    model = JOPATWorldModel(_tiny())
    opt = torch.optim.AdamW(model.parameters())
    random.gauss(0, 1)  # python's cached gaussian is part of the state
    np.random.randn()
    mgr = CheckpointManager(tmp_path)
    path = mgr.save(1, model, opt, extra={"history": [1.0]})
    payload = torch.load(path, weights_only=True)  # plain torch, no allowlist
    assert isinstance(payload["rng"]["numpy"]["keys"], torch.Tensor)
    expected = _draws()
    mgr.load(path)
    assert _draws() == expected
    # a checkpoint in the old layout (numpy's tuple state with an ndarray) still resumes, exactly
    payload["rng"] = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    torch.save(payload, tmp_path / "ckpt_00000002.pt")
    expected = _draws()
    mgr.load(tmp_path / "ckpt_00000002.pt")
    assert _draws() == expected
    # what weights_only=True could not read back is refused before anything is written
    with pytest.raises(TypeError, match=r"payload\['extra'\]\['where'\]: a pathlib.*PosixPath"):
        mgr.save(3, model, extra={"where": tmp_path})
    assert mgr.latest().name == "ckpt_00000002.pt"


def test_convert_rewrites_a_trusted_pickled_checkpoint_as_a_weights_only_one(tmp_path, capsys):
    model = JOPATWorldModel(_tiny())
    mgr = CheckpointManager(tmp_path / "old")
    path = mgr.save(1, model)
    payload = torch.load(path, weights_only=True)
    payload["recipe_config"] = OmegaConf.create({"lr": 1e-3, "tags": ["a"]})  # an object: needs pickle
    torch.save(payload, path)
    with pytest.raises(UnsafeCheckpointError, match=r"omegaconf"):
        mgr.load(path, model=JOPATWorldModel(_tiny()))
    new = tmp_path / "new" / "ckpt_00000001.pt"
    assert checkpoint_io_main(["convert", str(path), str(new)]) == 0
    assert "weights_only=True" in capsys.readouterr().out
    converted = torch.load(new, weights_only=True)
    assert converted["recipe_config"] == {"lr": 1e-3, "tags": ["a"]}
    target = JOPATWorldModel(_tiny())
    CheckpointManager(new.parent).load(new, model=target)
    assert all(torch.equal(a, b) for a, b in zip(model.trainable_state_dict().values(),
                                                 target.trainable_state_dict().values()))
    assert os.path.getsize(path) > 0  # OLD is left as it was

"""The paper's pretrained encoders: the missing-weight error, the loaders on the real file layouts,
the ``python -m jopat_rl.pretrained_weights`` report and manifest, and the paper-scale recipes end to end.

The weights are stand-ins made here in the real layouts (no network, no download): a small random
``AutoencoderKL`` saved with ``save_pretrained`` with SDXL's config keys (``scaling_factor`` 0.13025,
4 latent channels, 4 down blocks: 8x downsampling), and a ``torch.save(resnet18().state_dict())``
file named like torchvision's. The references are diffusers and torchvision themselves.
"""

import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torchvision

from jopat_rl import JOPATConfig
from jopat_rl.pretrained_weights import RESNET18_FILENAME, SDXL_VAE_DIRNAME, MissingWeightsError, main, weight_problems

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

pytestmark = pytest.mark.usefixtures("one_thread")


def make_sdxl_layout_vae(folder, scaling_factor=0.13025, blocks=4, latent_channels=4, seed=0) -> Path:
    """A random AutoencoderKL in the folder layout of stabilityai/sdxl-vae (its config keys; tiny channels)."""
    from diffusers import AutoencoderKL

    torch.manual_seed(seed)
    vae = AutoencoderKL(in_channels=3, out_channels=3, block_out_channels=(8, 8, 16, 16)[:blocks],
                        down_block_types=("DownEncoderBlock2D",) * blocks, up_block_types=("UpDecoderBlock2D",) * blocks,
                        layers_per_block=1, act_fn="silu", norm_num_groups=4, latent_channels=latent_channels,
                        sample_size=1024, scaling_factor=scaling_factor, force_upcast=True)
    vae.save_pretrained(folder)  # config.json + diffusion_pytorch_model.safetensors
    return Path(folder)


def make_resnet18_file(path, seed=0) -> Path:
    torch.manual_seed(seed)
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    return Path(path)


def make_weights_dir(root) -> Path:
    """Both stand-in weights where ``python -m jopat_rl.pretrained_weights`` puts the real ones."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    make_sdxl_layout_vae(root / SDXL_VAE_DIRNAME)
    make_resnet18_file(root / RESNET18_FILENAME)
    return root


@pytest.fixture(scope="module")
def weights_root(tmp_path_factory):
    return make_weights_dir(tmp_path_factory.mktemp("weights"))


# ----------------------------------------------------------------------------- the missing-weight error
def test_paper_without_weights_names_each_missing_weight(tmp_path, monkeypatch):
    monkeypatch.setenv("JOPAT_WEIGHTS", str(tmp_path / "none"))
    with pytest.raises(MissingWeightsError) as err:
        JOPATConfig.paper()
    msg = str(err.value)
    assert err.value.missing == ["sdxl_vae", "resnet18"]
    for needle in ("stabilityai/sdxl-vae", "config.json", "diffusion_pytorch_model.safetensors",
                   "ResNet18_Weights.IMAGENET1K_V1", "resnet18-f37072fd.pth", "python -m jopat_rl.pretrained_weights",
                   str(tmp_path / "none" / "sdxl-vae"), str(tmp_path / "none" / "resnet18-f37072fd.pth"),
                   "paper_architecture"):
        assert needle in msg, needle
    # an explicit path is named as given
    with pytest.raises(MissingWeightsError, match=r"encoder_weights='/no/such.pth' is not a file"):
        JOPATConfig.paper(encoder_weights="/no/such.pth")


def test_paper_takes_its_weights_from_the_weights_dir(weights_root, monkeypatch):
    monkeypatch.setenv("JOPAT_WEIGHTS", str(weights_root))
    cfg = JOPATConfig.paper()
    assert cfg.latent_encoder == "sdxl_vae"
    assert cfg.latent_encoder_path == str(weights_root / "sdxl-vae")
    assert cfg.encoder_weights == str(weights_root / "resnet18-f37072fd.pth")
    stand_in = JOPATConfig.paper_architecture()
    assert (stand_in.latent_encoder, stand_in.encoder_weights) == ("pooled_pixels", None)
    # same shapes: only the encoders' weights differ
    assert cfg.replace(latent_encoder="pooled_pixels", latent_encoder_path=None, encoder_weights=None) == stand_in


def test_vae_folder_problems_are_named(tmp_path):
    def problems(folder):
        cfg = JOPATConfig.paper_architecture(latent_encoder="sdxl_vae", latent_encoder_path=str(folder))
        return weight_problems(cfg).get("sdxl_vae", "")

    folder = make_sdxl_layout_vae(tmp_path / "vae")
    assert problems(folder) == ""
    (folder / "diffusion_pytorch_model.safetensors").unlink()
    assert "lacks ['diffusion_pytorch_model.safetensors']" in problems(folder)
    assert "scaling_factor is 0.18215, expected the SDXL VAE's 0.13025" in problems(
        make_sdxl_layout_vae(tmp_path / "sd15", scaling_factor=0.18215))
    assert "3 down blocks, a downsampling of 4" in problems(make_sdxl_layout_vae(tmp_path / "b3", blocks=3))
    assert "latent_channels is 8, the model config's latent_channels is 4" in problems(
        make_sdxl_layout_vae(tmp_path / "c8", latent_channels=8))
    # the model refuses to be built, naming the weight, before loading anything
    from jopat_rl.modules import JOPATWorldModel

    with pytest.raises(MissingWeightsError, match="sdxl_vae.*down blocks"):
        JOPATWorldModel(JOPATConfig.paper_architecture(latent_encoder="sdxl_vae", latent_encoder_path=str(tmp_path / "b3")))


# ----------------------------------------------------------------------------- the SDXL VAE loader
def _small_vae_cfg(folder):
    return JOPATConfig.paper_architecture(image_size=64, latent_encoder="sdxl_vae", latent_encoder_path=str(folder))


def test_sdxl_vae_loader_equals_diffusers_posterior_mean(weights_root):
    from diffusers import AutoencoderKL

    from jopat_rl.modules.latent_encoder import SDXLVAELatentEncoder, make_latent_encoder

    folder = weights_root / "sdxl-vae"
    enc = make_latent_encoder(_small_vae_cfg(folder))
    assert isinstance(enc, SDXLVAELatentEncoder) and enc.scaling_factor == 0.13025
    frames = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    ref_vae = AutoencoderKL.from_pretrained(folder).eval()
    with torch.no_grad():
        dist = ref_vae.encode(frames.float() / 127.5 - 1.0).latent_dist  # inputs in [-1, 1]
        ref = dist.mean * ref_vae.config.scaling_factor
        sample = dist.sample(generator=torch.Generator().manual_seed(0)) * ref_vae.config.scaling_factor
    out = enc(frames)
    assert out.shape == (3, 4, 8, 8) and out.dtype == torch.float32
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-6)
    assert (out - sample).abs().max() > 1e-3  # the mean, not a sample
    # [0, 1] floats are the same frames; a caller's autocast does not change the VAE's dtype
    torch.testing.assert_close(enc(frames.float() / 255.0), ref, rtol=0, atol=1e-6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        torch.testing.assert_close(enc(frames), ref, rtol=0, atol=1e-6)
    assert not any(p.requires_grad for p in enc.parameters())


def test_sdxl_vae_refuses_fp16_and_runs_bf16(weights_root):
    from jopat_rl.modules.latent_encoder import SDXLVAELatentEncoder

    folder = weights_root / "sdxl-vae"
    with pytest.raises(ValueError, match="float16, but the SDXL VAE overflows to NaN in float16"):
        SDXLVAELatentEncoder(folder, dtype=torch.float16)
    enc = SDXLVAELatentEncoder(folder)
    frames = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    ref = enc(frames)
    with pytest.raises(ValueError, match="parameters: got torch.float16"):
        enc.half()(frames)
    bf16 = SDXLVAELatentEncoder(folder, dtype=torch.bfloat16)
    out = bf16(frames)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    assert (out - ref).abs().max() < 0.05 * ref.abs().max() + 1e-3


def test_sdxl_vae_shape_is_checked_at_load_time(weights_root):
    from jopat_rl.modules.latent_encoder import SDXLVAELatentEncoder

    SDXLVAELatentEncoder(weights_root / "sdxl-vae", expected=(4, 28, 224))  # the paper's 224 -> 4x28x28
    with pytest.raises(ValueError, match=r"a 64x64 frame encodes to \(4, 8, 8\), but the model config expects "
                                         r"\(latent_channels, latent_size, latent_size\) = \(4, 7, 7\)"):
        SDXLVAELatentEncoder(weights_root / "sdxl-vae", expected=(4, 7, 64))


# ----------------------------------------------------------------------------- the ResNet-18 loader
def test_resnet18_state_dict_file_loads_into_the_encoder(weights_root):
    from jopat_rl.modules import ObservationEncoder

    path = weights_root / "resnet18-f37072fd.pth"
    saved = torch.load(path, weights_only=True)
    enc = ObservationEncoder(JOPATConfig.paper_architecture(encoder_weights=str(path)))
    own = enc.backbone.state_dict()
    assert set(own) == {k for k in saved if not k.startswith("fc.")}
    for k in own:
        torch.testing.assert_close(own[k], saved[k], rtol=0, atol=0)
    fresh = ObservationEncoder(JOPATConfig.paper_architecture())  # random init: differs
    assert not torch.equal(fresh.backbone.state_dict()["conv1.weight"], saved["conv1.weight"])


def test_resnet18_wrong_file_gives_a_clear_error(tmp_path):
    from jopat_rl.modules.observation_encoder import load_resnet18

    torch.save(torchvision.models.resnet34(weights=None).state_dict(), tmp_path / "r34.pth")
    with pytest.raises(ValueError, match=r"is not a torchvision ResNet-18 state_dict: 0 keys missing .*unexpected "
                                         r"\['layer1.2.*expected torchvision's ResNet-18 state_dict"):
        load_resnet18(tmp_path / "r34.pth")
    (tmp_path / "text.pth").write_text("not a checkpoint")
    with pytest.raises(ValueError, match=r"could not be read as tensors .*resnet18-f37072fd.pth"):
        load_resnet18(tmp_path / "text.pth")
    torch.save({"model": torchvision.models.resnet18(weights=None)}, tmp_path / "module.pth")  # a pickled module
    with pytest.raises(ValueError, match="could not be read as tensors"):
        load_resnet18(tmp_path / "module.pth")
    torch.save([torch.zeros(1)], tmp_path / "list.pth")
    with pytest.raises(ValueError, match="holds a list, not a state_dict of tensors"):
        load_resnet18(tmp_path / "list.pth")
    with pytest.raises(FileNotFoundError, match="is not a file; expected torchvision's ResNet-18 state_dict"):
        load_resnet18(tmp_path / "missing.pth")


# ----------------------------------------------------------------------------- python -m jopat_rl.pretrained_weights
def test_weights_command_offline_reports_what_is_missing(tmp_path, weights_root, capsys):
    assert main(["--dir", str(tmp_path), "--offline"]) == 1
    err = capsys.readouterr().err
    for needle in ("sdxl_vae", "resnet18", "stabilityai/sdxl-vae", "ResNet18_Weights.IMAGENET1K_V1",
                   str(tmp_path / "sdxl-vae"), str(tmp_path / "resnet18-f37072fd.pth"), "config.json"):
        assert needle in err, needle
    assert not (tmp_path / "manifest.json").exists()
    # only the missing one is reported
    make_sdxl_layout_vae(tmp_path / "sdxl-vae")
    assert main(["--dir", str(tmp_path), "--offline"]) == 1
    err = capsys.readouterr().err
    assert "- resnet18" in err and "- sdxl_vae" not in err
    # the module entry point, as a user runs it (HF_HUB_OFFLINE: no download is tried)
    empty = tmp_path / "empty"
    proc = subprocess.run([sys.executable, "-m", "jopat_rl.pretrained_weights", "--dir", str(empty)], capture_output=True,
                          text=True, cwd=ROOT, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 1 and "stabilityai/sdxl-vae" in proc.stderr, proc.stderr


def test_weights_command_records_sha256_checksums(tmp_path, capsys):
    root = make_weights_dir(tmp_path / "w")
    assert main(["--dir", str(root), "--offline"]) == 0
    out = capsys.readouterr()
    assert "sdxl_vae: ok" in out.out and "resnet18: ok" in out.out
    assert "not the ImageNet weights torchvision publishes" in out.err  # a stand-in file, named like the real one
    manifest = json.loads((root / "manifest.json").read_text())
    files = {**manifest["sdxl_vae"]["files"], **manifest["resnet18"]["files"]}
    assert set(files) == {"sdxl-vae/config.json", "sdxl-vae/diffusion_pytorch_model.safetensors",
                          "resnet18-f37072fd.pth"}
    for rel, rec in files.items():
        data = (root / rel).read_bytes()
        assert rec == {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}, rel
    assert manifest["sdxl_vae"]["source"].startswith("the Hugging Face repo stabilityai/sdxl-vae")
    # a changed file is reported against the recorded checksum, and the manifest is kept
    make_resnet18_file(root / "resnet18-f37072fd.pth", seed=1)
    assert main(["--dir", str(root), "--offline"]) == 1
    assert "resnet18: checksum mismatch" in capsys.readouterr().out
    assert json.loads((root / "manifest.json").read_text()) == manifest


# ----------------------------------------------------------------------------- the paper-scale recipes
def _cfg(recipe, name, overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / recipe), version_base=None):
        return compose(config_name=name, overrides=overrides)


@pytest.fixture()
def no_data_work(monkeypatch):
    from recipes.common import builders

    def fail(*a, **k):
        raise AssertionError("data work started before the weights were checked")

    for name in ("make_metaworld_data", "make_folder_data", "make_synthetic_data"):
        monkeypatch.setattr(builders, name, fail)


@pytest.mark.parametrize("recipe, name, extra", [
    ("pretrain", "paper_libero90", ["data.root={tmp}"]),
    ("pretrain", "paper_droid_so101", ["data.folder={tmp}"]),
    ("finetune", "paper_libero", ["data.root={tmp}", "init_from=null"]),
])
def test_paper_recipe_without_weights_stops_before_any_work(recipe, name, extra, tmp_path, monkeypatch, no_data_work):
    import importlib

    from recipes.common.recipe_config import RecipeConfigError

    monkeypatch.setenv("JOPAT_WEIGHTS", str(tmp_path / "no_weights"))
    run_dir = tmp_path / "run"
    cfg = _cfg(recipe, name, [f"run_dir={run_dir}", f"work_dir={tmp_path}/cache",
                              *[e.format(tmp=tmp_path) for e in extra]])
    with pytest.raises(RecipeConfigError) as err:
        importlib.import_module(f"recipes.{recipe}.main").run(cfg)
    msg = str(err.value)
    for needle in ("model (preset paper)", "sdxl_vae", "resnet18", "stabilityai/sdxl-vae", "ResNet18_Weights.IMAGENET1K_V1"):
        assert needle in msg, needle
    assert not run_dir.exists() and not (tmp_path / "cache").exists()


def test_evaluate_with_a_checkpoint_whose_weights_are_missing_stops_before_any_work(tmp_path):
    from jopat_rl.atomic import atomic_torch_save
    from jopat_rl.modules import JOPATWorldModel
    from recipes.common.recipe_config import RecipeConfigError
    from recipes.evaluate import main

    model = JOPATWorldModel(JOPATConfig.tiny(depth=1, action_dim=7))
    config = {**model.cfg.to_dict(), "latent_encoder": "sdxl_vae", "latent_encoder_path": str(tmp_path / "gone")}
    atomic_torch_save({"config": config, "state_dict": model.trainable_state_dict()}, tmp_path / "model_ema.pt")
    run_dir = tmp_path / "eval"
    cfg = _cfg("evaluate", "libero", [f"checkpoint={tmp_path}/model_ema.pt", f"run_dir={run_dir}"])
    with pytest.raises(RecipeConfigError, match=r"(?s)model_ema.pt: .*sdxl_vae.*stabilityai/sdxl-vae.*override the "
                                                r"paths the checkpoint recorded"):
        main.run(cfg)
    assert not run_dir.exists()


@pytest.mark.slow
def test_paper_recipes_run_two_steps_end_to_end_on_the_cpu(tmp_path, monkeypatch, capsys):
    """pretrain (paper_libero90) -> finetune (paper_libero) -> evaluate (libero) at paper scale (depth 12,
    hidden 768, 224x224) with the stand-in weights in the real layouts; synthetic data, batch 1, 2 steps.
    104-245 s on the shared 2-core CPU (1 torch thread), hence slow."""
    pytest.importorskip("libero.libero", reason="the LIBERO evaluation needs the [libero] extra")
    from jopat_rl.modules.latent_encoder import SDXLVAELatentEncoder
    from jopat_rl.training import load_world_model
    from recipes.evaluate import main as evaluate
    from recipes.finetune import main as finetune
    from recipes.pretrain import main as pretrain

    weights = make_weights_dir(tmp_path / "weights")
    monkeypatch.setenv("JOPAT_WEIGHTS", str(weights))
    common = ["data.kind=synthetic", "data.num_samples=2", f"data.root={tmp_path}", f"work_dir={tmp_path}/cache",
              "logger=none", "progress=false"]
    t0 = time.perf_counter()
    pre = pretrain.run(_cfg("pretrain", "paper_libero90", [
        *common, f"run_dir={tmp_path}/pre", "pretrain.steps=2", "pretrain.batch_size=1", "pretrain.log_every=1"]))
    t1 = time.perf_counter()
    ft = finetune.run(_cfg("finetune", "paper_libero", [
        *common, f"run_dir={tmp_path}/ft", f"init_from={pre['model_ema']}", "finetune.steps=2",
        "finetune.batch_size=1", "finetune.log_every=1"]))
    t2 = time.perf_counter()
    ev = evaluate.run(_cfg("evaluate", "libero", [
        f"checkpoint={ft['model_ema']}", f"run_dir={tmp_path}/ev", "env.tasks=[libero_spatial:0]", "env.max_steps=2",
        "eval.episodes=1"]))
    t3 = time.perf_counter()
    assert pre["steps"] == 2 and ft["steps"] == 2
    assert all(torch.isfinite(torch.tensor(r["final_loss"])) for r in (pre, ft))
    (row,) = ev["results"].values()
    assert row["episodes"] == 1
    model = load_world_model(ft["model_ema"])
    assert isinstance(model.target_encoder, SDXLVAELatentEncoder)
    assert (model.cfg.depth, model.cfg.hidden_dim, model.cfg.image_size) == (12, 768, 224)
    assert model.cfg.latent_encoder_path == str(weights / "sdxl-vae")
    assert model.cfg.encoder_weights == str(weights / "resnet18-f37072fd.pth")
    with capsys.disabled():
        print(f"\npaper-scale recipes on the CPU: pretrain {t1 - t0:.0f} s, finetune {t2 - t1:.0f} s, "
              f"evaluate {t3 - t2:.0f} s")


def test_one_paper_build_reads_the_weight_files_once(weights_root, monkeypatch):
    """paper(), the recipes' up-front check and the model that loads the weights share one check per config."""
    import jopat_rl.pretrained_weights as pw

    monkeypatch.setenv("JOPAT_WEIGHTS", str(weights_root))
    calls = []
    real = pw.weight_problems
    monkeypatch.setattr(pw, "weight_problems", lambda cfg: calls.append(cfg) or real(cfg))
    cfg = JOPATConfig.paper()
    pw.check_weights(cfg)
    pw.check_weights(cfg)
    assert len(calls) == 1
    other = cfg.replace(latent_encoder_path=str(weights_root / "elsewhere"))  # another config: checked again
    with pytest.raises(MissingWeightsError, match="sdxl_vae"):
        pw.check_weights(other)
    assert len(calls) == 2

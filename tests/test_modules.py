"""Shapes, patching, frozen encoders and weight loading of the individual modules."""

import os

import pytest
import torch
import torchvision

from jopat_rl import JOPATConfig
from jopat_rl.modules import (
    JOPATWorldModel,
    ObservationEncoder,
    PooledPixelLatentEncoder,
    SDXLVAELatentEncoder,
    TrackHead,
    TrackPatchifier,
    VisibilityHead,
    task_index_of,
)
from jopat_rl.modules.patching import patchify_3d, unpatchify_3d
from jopat_rl.modules.track_patchifier import tracks_to_grid


def test_patchify_and_unpatchify_are_inverse():
    x = torch.randn(2, 3, 20, 25, 25)
    tokens = patchify_3d(x, (2, 5, 5))
    assert tokens.shape == (2, 10 * 5 * 5, 3 * 2 * 5 * 5)
    torch.testing.assert_close(unpatchify_3d(tokens, (2, 5, 5), (20, 25, 25)), x)


def test_patchify_token_order_matches_conv3d():
    x = torch.randn(1, 2, 4, 10, 10)
    conv = torch.nn.Conv3d(2, 7, kernel_size=(2, 5, 5), stride=(2, 5, 5))
    via_conv = conv(x).flatten(2).transpose(1, 2)
    via_patch = patchify_3d(x, (2, 5, 5)) @ conv.weight.reshape(7, -1).T + conv.bias
    torch.testing.assert_close(via_conv, via_patch, atol=1e-5, rtol=1e-5)


def test_tracks_to_grid_layout_and_padding():
    tracks = torch.arange(19 * 625 * 2, dtype=torch.float32).view(1, 19, 625, 2)
    g = tracks_to_grid(tracks, (25, 25), 1)
    assert g.shape == (1, 2, 20, 25, 25)
    # point n = row * 25 + col; channel 0 is x, 1 is y
    torch.testing.assert_close(g[0, 0, 3, 2, 7], tracks[0, 3, 2 * 25 + 7, 0])
    torch.testing.assert_close(g[0, 1, 19], g[0, 1, 18])  # replicated last step


def test_track_branch_shapes_paper():
    cfg = JOPATConfig.paper_architecture()
    tok = TrackPatchifier.from_config(cfg)(torch.randn(3, 19, 625, 2))
    assert tok.shape == (3, 250, 768)
    assert TrackHead.from_config(cfg)(tok).shape == (3, 19, 625, 2)
    assert VisibilityHead.from_config(cfg)(tok).shape == (3, 19, 625)


def test_track_head_inverts_the_patchifier_layout():
    """The round trip tracks -> TrackPatchifier -> TrackHead is the identity when the head's linear
    map is the pseudo-inverse of the Conv3d's: the head un-patchifies in the patchifier's order,
    drops exactly the replicated padding step and puts x/y back in their channels."""
    cfg = JOPATConfig.tiny()  # 100-d patches (2 x 2 x 5 x 5) in a 128-d token
    torch.manual_seed(0)
    patchifier, head = TrackPatchifier.from_config(cfg), TrackHead.from_config(cfg)
    w = patchifier.conv.weight.reshape(cfg.hidden_dim, -1)  # [D, 2*pt*ph*pw]
    with torch.no_grad():
        patchifier.conv.bias.zero_()
        head.linear.weight.copy_(torch.linalg.pinv(w))
        head.linear.bias.zero_()
    tracks = torch.randn(2, cfg.track_horizon, cfg.num_track_points, 2)
    torch.testing.assert_close(head(patchifier(tracks)), tracks, atol=1e-4, rtol=1e-4)


def test_displacement_tracks_are_zero_at_rest_and_round_trip():
    from jopat_rl.tracks.grid import query_grid

    cfg = JOPATConfig.tiny(track_coordinates="displacement", track_displacement_scale=4.0)
    model = JOPATWorldModel(cfg)
    q = query_grid(64, 64, 10)
    still = q.expand(3, cfg.track_horizon, -1, -1)
    assert model.normalize_tracks(still).abs().max() == 0  # no motion is the zero of the variable
    moved = still + torch.tensor([8.0, -4.0])  # 8 px = image_size / (2 * scale) -> 1
    torch.testing.assert_close(model.normalize_tracks(moved)[0, 0, 0], torch.tensor([1.0, -0.5]))
    torch.testing.assert_close(model.denormalize_tracks(model.normalize_tracks(moved)), moved)
    absolute = JOPATWorldModel(JOPATConfig.tiny())
    torch.testing.assert_close(absolute.denormalize_tracks(absolute.normalize_tracks(moved)), moved)
    assert "track_queries" not in model.state_dict()  # derived from the config, not saved


def test_new_diffusion_fields_are_validated():
    with pytest.raises(ValueError, match=r"prediction_type\['track'\]='x0'"):
        JOPATConfig.tiny(prediction_type={"track": "x0"})
    with pytest.raises(ValueError, match="diffused modalities"):
        JOPATConfig.tiny(prediction_type={"visibility": "sample"})
    with pytest.raises(ValueError, match="track_coordinates"):
        JOPATConfig.tiny(track_coordinates="polar")
    with pytest.raises(ValueError, match="square track_grid"):
        JOPATConfig.tiny(track_coordinates="displacement", track_grid=(10, 5), track_patch=(2, 5, 5))
    with pytest.raises(ValueError, match="clip_track"):
        JOPATConfig.tiny(clip_track=-1.0)
    cfg = JOPATConfig.tiny(prediction_type={"track": "sample"})
    assert [cfg.prediction_type_of(m) for m in ("action", "latent", "track")] == ["epsilon", "epsilon", "sample"]
    assert JOPATConfig.from_dict(cfg.to_dict()) == cfg


def test_visibility_is_never_an_input():
    cfg = JOPATConfig.tiny()
    patchifier = TrackPatchifier.from_config(cfg)
    assert patchifier.conv.in_channels == 2
    import inspect

    assert list(inspect.signature(JOPATWorldModel.denoise).parameters) == ["self", "x", "timesteps", "cond", "keep"]


def test_heads_are_zero_initialised():
    model = JOPATWorldModel(JOPATConfig.tiny())
    shapes = model.sample_shapes(2)
    x = {m: torch.randn(s) for m, s in shapes.items()}
    t = {m: torch.full((2,), 5) for m in shapes}
    out = model.denoise(x, t, torch.randn(2, 128))
    for v in out.values():
        assert torch.count_nonzero(v) == 0


def test_observation_encoder_paper_shape_and_frame_dependence():
    cfg = JOPATConfig.paper_architecture()
    enc = ObservationEncoder(cfg).eval()
    frames = torch.randint(0, 256, (2, 2, 3, 224, 224), dtype=torch.uint8)
    with torch.no_grad():
        c = enc(frames)
        frames2 = frames.clone()
        frames2[:, 0] = 255 - frames2[:, 0]  # change only o_{t-1}
        c2 = enc(frames2)
    assert c.shape == (2, 768)
    assert not torch.allclose(c, c2), "the previous frame must influence c_t"


def test_resnet_weights_load_from_local_file(tmp_path):
    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    enc = ObservationEncoder(JOPATConfig.tiny(encoder_backbone="resnet18", encoder_weights=str(path)))
    torch.testing.assert_close(enc.backbone.conv1.weight, ref.conv1.weight)
    torch.testing.assert_close(enc.backbone.layer4[1].bn2.running_var, ref.layer4[1].bn2.running_var)
    with pytest.raises(FileNotFoundError, match="not found"):
        ObservationEncoder(JOPATConfig.tiny(encoder_backbone="resnet18", encoder_weights=str(tmp_path / "nope.pth")))
    torch.save({"foo": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a torchvision ResNet-18"):
        ObservationEncoder(JOPATConfig.tiny(encoder_backbone="resnet18", encoder_weights=str(tmp_path / "bad.pth")))


def test_state_input_is_optional_and_used():
    cfg = JOPATConfig.tiny(state_dim=5)
    enc = ObservationEncoder(cfg)
    frames = torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8)
    torch.nn.init.normal_(enc.proj[-1].weight)
    a, b = enc(frames, torch.zeros(2, 5)), enc(frames, torch.ones(2, 5))
    assert not torch.allclose(a, b)


def test_task_embedding_conditioning():
    names = ("open the drawer", "push the button")
    cfg = JOPATConfig.tiny(task_conditioning="embedding", task_names=names)
    enc = ObservationEncoder(cfg)
    frames = torch.randint(0, 256, (1, 2, 3, 64, 64), dtype=torch.uint8).expand(2, -1, -1, -1, -1)
    idx = task_index_of(names, ["open the drawer", "push the button"])
    c = enc(frames, task_index=idx)
    assert not torch.allclose(c[0], c[1]), "same frames, different tasks -> different c_t"
    with pytest.raises(KeyError, match="unknown task strings"):
        task_index_of(names, "fly")
    with pytest.raises(ValueError, match=r"task_index.*\[0, 2\)"):
        enc(frames, task_index=torch.tensor([0, 5]))


def test_pooled_pixel_latent_encoder_shape_and_determinism():
    enc = PooledPixelLatentEncoder()
    frames = torch.randint(0, 256, (3, 3, 224, 224), dtype=torch.uint8)
    z = enc(frames)
    assert z.shape == (3, 4, 28, 28)
    torch.testing.assert_close(z, enc(frames))
    flat = torch.full((1, 3, 224, 224), 255, dtype=torch.uint8)
    torch.testing.assert_close(enc(flat)[:, :3], torch.ones(1, 3, 28, 28))  # white -> +1
    assert enc(flat)[:, 3].abs().max() < 1e-4  # no texture


def _tiny_vae_folder(path):
    from diffusers import AutoencoderKL

    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(8, 8, 16, 16),
        layers_per_block=1,
        latent_channels=4,
        norm_num_groups=4,
        sample_size=64,
        scaling_factor=0.13025,
    )
    vae.save_pretrained(path)
    return vae


def test_sdxl_vae_loader_from_local_folder_applies_scaling(tmp_path):
    """Exercised with a small randomly initialised AutoencoderKL saved by the test (no SDXL weights here)."""
    folder = tmp_path / "vae"
    ref = _tiny_vae_folder(folder).eval()
    enc = SDXLVAELatentEncoder(folder)
    frames = torch.randint(0, 256, (2, 3, 224, 224), dtype=torch.uint8)
    z = enc(frames)
    assert z.shape == (2, 4, 28, 28)
    with torch.no_grad():
        expected = ref.encode(frames.float() / 127.5 - 1).latent_dist.mean * 0.13025
    torch.testing.assert_close(z, expected, atol=1e-5, rtol=1e-4)
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.vae.training
    with pytest.raises(FileNotFoundError):
        SDXLVAELatentEncoder(tmp_path / "missing")


def test_world_model_with_sdxl_vae_config(tmp_path):
    folder = tmp_path / "vae"
    _tiny_vae_folder(folder)
    cfg = JOPATConfig.tiny(latent_encoder="sdxl_vae", latent_encoder_path=str(folder))
    model = JOPATWorldModel(cfg)
    z = model.encode_future(torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8))
    assert z.shape == (2, 2, 4, 8, 8)
    # Frozen VAE weights are not part of the saved checkpoint.
    assert not any(k.startswith("target_encoder.") for k in model.trainable_state_dict())


def test_save_and_load_round_trip_keeps_normalisation(tmp_path):
    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    model.action_norm.set_stats(torch.tensor([-2.0, 0, 0, 0]), torch.tensor([2.0, 1, 1, 1]))
    path = tmp_path / "ckpt" / "model.pt"
    model.save(path)
    assert os.listdir(path.parent) == ["model.pt"]  # no temp file left behind
    loaded = JOPATWorldModel.load(path)
    assert loaded.cfg == cfg
    torch.testing.assert_close(loaded.action_norm.scale, model.action_norm.scale)
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)


def test_modules_compose_as_tensordict_modules():
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule, TensorDictSequential

    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    seq = TensorDictSequential(
        TensorDictModule(model.obs_encoder, in_keys=["pixels_history"], out_keys=["obs_feature"]),
        TensorDictModule(model.encode_future, in_keys=["future_pixels"], out_keys=["future_latent"]),
    )
    td = TensorDict(
        {
            "pixels_history": torch.randint(0, 256, (3, 2, 3, 64, 64), dtype=torch.uint8),
            "future_pixels": torch.randint(0, 256, (3, 2, 3, 64, 64), dtype=torch.uint8),
        },
        batch_size=[3],
    )
    out = seq(td)
    assert out["obs_feature"].shape == (3, 128) and out["future_latent"].shape == (3, 2, 4, 8, 8)


def test_forward_dynamics_holds_actions_fixed():
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    model.action_norm.set_stats(-2 * torch.ones(4), 2 * torch.ones(4))
    frames = torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8)
    actions = torch.rand(2, 19, 4) * 4 - 2
    out = model.predict(frames, fixed_action=actions)
    torch.testing.assert_close(out["action"], actions)
    assert out["track"].shape == (2, 19, 100, 2) and out["latent"].shape == (2, 2, 4, 8, 8)
    with pytest.raises(KeyError, match="cannot fix"):
        JOPATWorldModel(cfg.replace(variant="action_only")).sample(torch.zeros(1, 128), fixed={"track": torch.zeros(1)})

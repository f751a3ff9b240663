"""JOPATLoss: ablation variants, action-free masking, padding masks and key handling."""

import pytest
import torch

from jopat_rl import VARIANTS, JOPATConfig
from jopat_rl.data.synthetic import make_synthetic_batch as make_batch
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.objectives import JOPATLoss


def _loss_and_grads(model, batch, seed=0, **loss_weights):
    torch.manual_seed(seed)
    model.zero_grad()
    out = JOPATLoss(model, **loss_weights)(batch.clone())
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    grads = {n: (p.grad.clone() if p.grad is not None else torch.zeros_like(p)) for n, p in model.named_parameters()}
    return out, grads


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_builds_and_trains_a_step(variant):
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(variant=variant)
    model = JOPATWorldModel(cfg)
    names = {n.split(".")[0] for n, _ in model.named_parameters()}
    assert ("latent_in" in names) == cfg.has_latent
    assert ("track_in" in names) == cfg.has_track
    assert ("visibility_head" in names) == cfg.has_visibility
    assert model.dit.seq_len == cfg.sequence_length
    loss = JOPATLoss(model)
    batch = make_batch(cfg, 2)
    expected = {"loss_action"} | ({"loss_latent"} if cfg.has_latent else set())
    expected |= {"loss_track"} if cfg.has_track else set()
    expected |= {"loss_visibility"} if cfg.has_visibility else set()
    out = loss(batch)
    assert {k for k in out.keys() if k.startswith("loss_")} == expected
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    sum(out[k] for k in expected).backward()
    opt.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters()))
    sample = model.predict(batch["pixels_history"])
    assert sample["action"].shape == (2, 19, cfg.action_dim)
    assert ("track" in sample) == cfg.has_track and ("latent" in sample) == cfg.has_latent


def _model_with_nonzero_heads(cfg):
    """Zero-initialised heads block every gradient; perturb them so that gradients can flow."""
    model = JOPATWorldModel(cfg)
    for p in model.parameters():
        if torch.count_nonzero(p) == 0:
            torch.nn.init.normal_(p, std=0.02)
    return model


def _action_branch(name: str, model) -> bool:
    return name.startswith(("action_in.", "action_head.", "dit.t_embedders.action.")) or name == "dit.modality_embed.action"


def test_action_free_batch_gives_zero_gradient_through_action_branch():
    cfg = JOPATConfig.tiny()
    model = _model_with_nonzero_heads(cfg)
    batch = make_batch(cfg, 3, action_free=torch.ones(3, dtype=torch.bool))
    out, grads = _loss_and_grads(model, batch)
    assert out["loss_action"].item() == 0.0
    action_grads = {n: g for n, g in grads.items() if _action_branch(n, model)}
    assert len(action_grads) >= 6
    for n, g in action_grads.items():
        assert torch.count_nonzero(g) == 0, f"{n} got gradient from action-free samples"
    act = model.dit.slices["action"]
    assert torch.count_nonzero(grads["dit.pos_embed"][:, act]) == 0
    # ... while the rest of the model does learn from the video.
    for n in ("latent_in.conv.weight", "track_in.conv.weight", "dit.blocks.0.qkv.weight", "obs_encoder.proj.0.weight"):
        assert torch.count_nonzero(grads[n]) > 0, n


def test_actions_of_action_free_samples_never_matter():
    """Mixed batch: replacing the action-free samples' actions (even by NaN) changes nothing."""
    cfg = JOPATConfig.tiny()
    model = _model_with_nonzero_heads(cfg)
    free = torch.tensor([False, True, False, True])
    a = make_batch(cfg, 4, action_free=free)
    b = a.clone()
    b["action_chunk"][1] = 123.0
    b["action_chunk"][3] = float("nan")
    out_a, g_a = _loss_and_grads(model, a)
    out_b, g_b = _loss_and_grads(model, b)
    for k in out_a.keys():
        torch.testing.assert_close(out_a[k], out_b[k])
    for n in g_a:
        torch.testing.assert_close(g_a[n], g_b[n], msg=n)
    assert out_a["loss_action"] > 0  # the labelled samples still train the action branch


def test_padding_masks_remove_steps_past_the_episode_end():
    cfg = JOPATConfig.tiny()
    model = _model_with_nonzero_heads(cfg)
    a = make_batch(cfg, 2)
    a["action_mask"] = torch.arange(19).expand(2, 19) < 12
    a["track_mask"] = torch.arange(19).expand(2, 19) < 12
    a["future_mask"] = torch.tensor([True, False])
    b = a.clone()
    # Padded entries must not influence the masked loss terms.
    b["visibility"][:, 12:] = ~b["visibility"][:, 12:]
    out_a, _ = _loss_and_grads(model, a)
    out_b, _ = _loss_and_grads(model, b)
    torch.testing.assert_close(out_a["loss_visibility"], out_b["loss_visibility"])
    # All steps masked -> zero loss, not NaN.
    c = a.clone()
    c["future_mask"] = torch.zeros(2, dtype=torch.bool)
    out_c, _ = _loss_and_grads(model, c)
    assert out_c["loss_latent"].item() == 0.0


def test_precomputed_latents_are_used_instead_of_pixels():
    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    batch = make_batch(cfg, 2)
    latent = model.encode_future(batch["future_pixels"])
    with_pixels = _loss_and_grads(model, batch)[0]
    batch2 = batch.exclude("future_pixels")
    batch2["future_latent"] = latent
    with_latent = _loss_and_grads(model, batch2)[0]
    torch.testing.assert_close(with_pixels["loss_latent"], with_latent["loss_latent"])


def test_keys_can_be_rewired():
    cfg = JOPATConfig.tiny()
    loss = JOPATLoss(JOPATWorldModel(cfg))
    loss.set_keys(action_chunk="expert_actions", pixels_history=("obs", "frames"))
    batch = make_batch(cfg, 2)
    batch["expert_actions"] = batch.pop("action_chunk")
    batch["obs", "frames"] = batch.pop("pixels_history")
    assert loss(batch)["loss_action"] > 0
    assert "expert_actions" in loss.in_keys


def test_loss_weights_scale_terms():
    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    batch = make_batch(cfg, 2)
    base = _loss_and_grads(model, batch)[0]
    scaled = _loss_and_grads(model, batch, lambda_track=3.0, lambda_visibility=0.0)[0]
    torch.testing.assert_close(scaled["loss_track"], 3 * base["loss_track"])
    assert scaled["loss_visibility"].item() == 0.0
    # the defaults are the config's lambdas, read by the parts
    from_config = _loss_and_grads(JOPATWorldModel(cfg.replace(lambda_track=3.0)), batch)[0]
    torch.testing.assert_close(from_config["loss_track"], 3 * base["loss_track"])
    with pytest.raises(ValueError, match=r"loss weights must be >= 0, got \{'track': -1.0\}"):
        JOPATLoss(model, lambda_track=-1.0)
    with pytest.raises(ValueError, match=r"loss weights for \['latent'\], but the world model's parts are"):
        JOPATLoss(JOPATWorldModel(cfg.replace(variant="track_only")), lambda_latent=2.0)


@pytest.mark.parametrize("prediction_type", ["sample", "v_prediction"])
def test_loss_regresses_the_target_of_each_prediction_type(prediction_type):
    """A denoiser that outputs the right target has zero loss: x0 for "sample", and the velocity
    sqrt(abar) eps - sqrt(1 - abar) x0 (written out here, not taken from diffusers) for "v_prediction"."""
    cfg = JOPATConfig.tiny(variant="track_only", prediction_type={"track": prediction_type, "action": "sample"})
    model = JOPATWorldModel(cfg)
    batch = make_batch(cfg, 3, seed=0)
    loss = JOPATLoss(model)
    seen = {}
    abar = model.sampler.alphas_cumprod

    def oracle(x, timesteps, cond, keep=None):
        out = {}
        for m in ("action", "track"):
            x0 = seen["x0"][m]
            a = abar[timesteps[m]].view(-1, *([1] * (x0.ndim - 1)))
            eps = (x[m] - a.sqrt() * x0) / (1 - a).sqrt()
            kind = cfg.prediction_type_of(m)
            out[m] = x0 if kind == "sample" else a.sqrt() * eps - (1 - a).sqrt() * x0
        out["visibility"] = torch.zeros(x["track"].shape[:-1])
        return out

    targets = loss._targets
    def spy(td, b):
        x0, masks = targets(td, b)
        seen["x0"] = x0
        return x0, masks

    loss._targets = spy
    model.denoise = oracle
    out = loss(batch)
    assert out["loss_action"] < 1e-9 and out["loss_track"] < 1e-9

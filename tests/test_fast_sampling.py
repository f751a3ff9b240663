"""The optimised sampling path agrees with the reference paths for the same noise.

Reference paths: ``JOPATWorldModel.sample`` (our DDIMSampler loop) and the UWM-style
baseline driven through diffusers' ``DDIMScheduler`` (``benchmarks/reference_sampler.py``).
Tolerance (fp32, CPU): ``atol=1e-4, rtol=1e-5`` on every returned tensor; the observed
differences are ~1e-5 on values of magnitude ~30 (random weights make the latents grow).
No timing assertions here: speed lives in benchmarks/bench_sampling.py.
"""

import pytest
import torch

from benchmarks.reference_sampler import ReferenceSampler
from jopat_rl import JOPATConfig
from jopat_rl.modules import JOPATWorldModel, make_jopat_policy
from jopat_rl.modules.fast_sampling import FastSampler, fast_sampler

ATOL, RTOL = 1e-4, 1e-5


def _model(variant: str, seed: int = 0) -> JOPATWorldModel:
    torch.manual_seed(seed)
    model = JOPATWorldModel(JOPATConfig.tiny(variant=variant)).eval()
    # AdaLN, final layer and heads start at zero (a fresh model predicts zero noise); give them
    # weights so that every path of the network matters for the comparison.
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad and bool((p == 0).all()):
                p.normal_(0.0, 0.05)
    model.action_norm.set_stats(-2 * torch.ones(model.cfg.action_dim), 3 * torch.ones(model.cfg.action_dim))
    return model


def _pixels(b: int = 3, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, 2, 3, 64, 64), dtype=torch.uint8, generator=g)


def _assert_same(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].shape == b[k].shape, k
        torch.testing.assert_close(a[k], b[k], atol=ATOL, rtol=RTOL, msg=lambda m, k=k: f"{k}: {m}")


@pytest.mark.parametrize("variant", ["joint", "action_only", "track_only", "latent_only", "no_visibility"])
def test_fast_sample_matches_reference_loop(variant):
    model = _model(variant)
    with torch.no_grad():
        cond = model.encode_observation(_pixels())
        ref = model.sample(cond, generator=torch.Generator().manual_seed(5))
    fast = FastSampler(model).sample(cond, generator=torch.Generator().manual_seed(5))
    _assert_same(ref, fast)
    assert ref["action"].abs().max() <= 1.0  # the clipped action branch is exercised
    assert ref["action"].std() > 0.1


@pytest.mark.parametrize("variant", ["joint", "track_only", "latent_only"])
def test_forward_dynamics_with_fixed_action_matches(variant):
    model = _model(variant, seed=2)
    a = torch.rand(3, 19, model.cfg.action_dim) * 2 - 1
    with torch.no_grad():
        cond = model.encode_observation(_pixels())
        ref = model.sample(cond, fixed={"action": a}, generator=torch.Generator().manual_seed(7))
    fast = FastSampler(model).sample(cond, fixed={"action": a}, generator=torch.Generator().manual_seed(7))
    _assert_same(ref, fast)
    torch.testing.assert_close(fast["action"], a)


def test_fixed_track_gives_actions_and_visibility():
    model = _model("joint", seed=3)
    tracks = torch.rand(2, 19, 100, 2) * 2 - 1
    with torch.no_grad():
        cond = model.encode_observation(_pixels(2))
        ref = model.sample(cond, fixed={"track": tracks}, generator=torch.Generator().manual_seed(1))
    fast = FastSampler(model).sample(cond, fixed={"track": tracks}, generator=torch.Generator().manual_seed(1))
    _assert_same(ref, fast)


def test_predict_matches_uwm_style_diffusers_baseline_and_model_predict():
    model = _model("joint", seed=4)
    px = _pixels(2)
    base = ReferenceSampler(model).predict(px, generator=torch.Generator().manual_seed(3))
    ref = model.predict(px, generator=torch.Generator().manual_seed(3))
    fast = model.predict(px, generator=torch.Generator().manual_seed(3), fast=True)
    _assert_same(ref, base)
    # raw units: tracks in pixels (x32) and actions in [-2, 3]
    for k in fast:
        scale = 32.0 if k == "track" else 2.5 if k == "action" else 1.0
        torch.testing.assert_close(fast[k], ref[k], atol=ATOL * scale, rtol=RTOL)
        torch.testing.assert_close(fast[k], base[k], atol=ATOL * scale, rtol=RTOL)


def test_explicit_noise_and_errors():
    model = _model("joint", seed=5)
    cond = torch.randn(2, model.cfg.hidden_dim)
    g = torch.Generator().manual_seed(0)
    noise = {m: torch.randn(s, generator=g) for m, s in model.sample_shapes(2).items()}
    with torch.no_grad():
        ref = model.sample(cond, noise={k: v.clone() for k, v in noise.items()})
    _assert_same(ref, model.sample(cond, noise=noise, fast=True))
    with pytest.raises(KeyError, match="cannot fix"):
        FastSampler(_model("action_only")).sample(cond[:, :128], fixed={"track": torch.zeros(2, 19, 100, 2)})
    with pytest.raises(ValueError, match="compile="):
        FastSampler(model, compile="everything")


def test_sampler_is_cached_outside_the_state_dict_and_never_stale():
    model = _model("joint", seed=6)
    keys = set(model.state_dict())
    s = fast_sampler(model)
    assert fast_sampler(model) is s and set(model.state_dict()) == keys
    cond = torch.randn(1, model.cfg.hidden_dim)
    with torch.no_grad():
        model.dit.blocks[0].adaLN[-1].weight.mul_(3.0)  # an "optimiser step" after the sampler was built
        ref = model.sample(cond, generator=torch.Generator().manual_seed(2))
    _assert_same(ref, s.sample(cond, generator=torch.Generator().manual_seed(2)))


def test_fast_policy_gives_the_same_chunk():
    from tensordict import TensorDict

    model = _model("joint", seed=7)
    td = lambda: TensorDict(  # noqa: E731
        {"pixels_history": _pixels(1), "is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1]
    )
    outs = []
    for fast in (False, True):
        policy = make_jopat_policy(model, fast=fast, generator=torch.Generator().manual_seed(9))
        outs.append(policy(td())["action_chunk"])
    torch.testing.assert_close(outs[0], outs[1], atol=ATOL * 2.5, rtol=RTOL)


@pytest.mark.slow
@pytest.mark.parametrize("scope", ["step", "loop"])
def test_compiled_path_matches(scope):
    """torch.compile (inductor, CPU): ~1-2 min of compilation per scope on 2 shared cores."""
    model = _model("joint", seed=8)
    with torch.no_grad():
        cond = model.encode_observation(_pixels(2))
        ref = model.sample(cond, generator=torch.Generator().manual_seed(4))
    fast = FastSampler(model, compile=scope).sample(cond, generator=torch.Generator().manual_seed(4))
    _assert_same(ref, fast)


# bf16 autocast is a separate, looser contract: same noise, same schedule, the network in bf16
# (8-bit mantissa), the DDIM update in fp32. Stated tolerance, in normalised units (actions and
# tracks in [-1, 1] after clipping): mean |diff| <= 0.02 and max |diff| <= 0.25 per modality.
BF16_MEAN, BF16_MAX = 0.02, 0.25


def test_bf16_sampler_stays_within_its_stated_tolerance_of_fp32():
    model = _model("joint", seed=6)
    with torch.no_grad():
        cond = model.encode_observation(_pixels())
        ref = model.sample(cond, generator=torch.Generator().manual_seed(9))
    low = FastSampler(model, autocast_dtype=torch.bfloat16).sample(cond, generator=torch.Generator().manual_seed(9))
    for k in ("action", "track"):
        d = (low[k].float() - ref[k]).abs()
        assert d.mean() <= BF16_MEAN and d.max() <= BF16_MAX, (k, float(d.mean()), float(d.max()))
        assert d.max() > 0  # it really ran in bf16
    agree = ((low["visibility"] > 0) == (ref["visibility"] > 0)).float().mean()
    assert agree >= 0.95, float(agree)


def test_bf16_weights_are_cast_from_the_live_parameters_at_every_chunk():
    model = _model("joint", seed=7)
    fast = FastSampler(model, autocast_dtype=torch.bfloat16)
    with torch.no_grad():
        cond = model.encode_observation(_pixels(2))
    before = fast.sample(cond, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for blk in model.dit.blocks:
            blk.mlp[2].weight.mul_(3.0)  # an optimiser step / load_state_dict between chunks
    after = fast.sample(cond, generator=torch.Generator().manual_seed(0))
    fresh = FastSampler(model, autocast_dtype=torch.bfloat16).sample(cond, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(before["action"], after["action"])
    torch.testing.assert_close(after["action"], fresh["action"], atol=0, rtol=0)


def test_fast_path_runs_the_models_own_modules():
    """One implementation: the sampler calls the blocks, the DiT and the patchifiers themselves."""
    model = _model("joint", seed=9)
    calls = {}
    for name in ("dit", "dit.blocks.0", "latent_in", "track_in", "action_head", "visibility_head"):
        model.get_submodule(name).register_forward_hook(lambda *_, n=name: calls.__setitem__(n, calls.get(n, 0) + 1))
    FastSampler(model).sample(torch.randn(2, model.cfg.hidden_dim), generator=torch.Generator().manual_seed(0))
    steps = model.cfg.num_inference_steps
    assert calls == {"dit": steps, "dit.blocks.0": steps, "latent_in": steps, "track_in": steps,
                     "action_head": steps, "visibility_head": 1}


def test_precomputed_dit_inputs_match_the_plain_forward():
    model = _model("joint", seed=10)
    dit, b = model.dit, 3
    g = torch.Generator().manual_seed(0)
    tokens = {m: torch.randn(b, model.dit.slices[m].stop - model.dit.slices[m].start, 128, generator=g)
              for m in dit.modalities}
    cond = torch.randn(b, 128, generator=g)
    steps = torch.tensor([90, 40, 0])
    with torch.no_grad():
        c_all = dit.step_condition(cond, {m: steps for m in dit.modalities})  # [S, B, D]
        for i, t in enumerate(steps):
            ts = {m: t.expand(b) for m in dit.modalities}
            ref = dit(tokens, cond, ts)
            torch.testing.assert_close(c_all[i], dit.condition(cond, ts), atol=1e-5, rtol=1e-5)
            blocks, final = dit.modulation(c_all)
            mod = ([tuple(x[i] for x in blk) for blk in blocks], tuple(x[i] for x in final))
            weights = [blk.linear_weights() for blk in dit.blocks]
            for fused in (False, True):
                # "track" given as already-embedded tokens, as the sampler passes a fixed modality
                const = dit.token_constants(b, {"track": tokens["track"]})
                rest = {m: v for m, v in tokens.items() if m != "track"}
                out = dit(rest, modulation=mod, constants=const, weights=weights, fused=fused)
                for m in dit.modalities:
                    torch.testing.assert_close(out[m], ref[m], atol=1e-5, rtol=1e-5)


def test_gemm_patchifiers_equal_the_conv3d():
    model = _model("joint", seed=11)
    g = torch.Generator().manual_seed(0)
    shapes = model.sample_shapes(3)
    with torch.no_grad():
        for mod, x in ((model.latent_in, torch.randn(shapes["latent"], generator=g)),
                       (model.track_in, torch.rand(shapes["track"], generator=g) * 2 - 1)):
            torch.testing.assert_close(mod(x, gemm=True), mod(x), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("prediction_type", [{"track": "sample", "latent": "v_prediction"}, "v_prediction"])
def test_per_modality_prediction_types_agree_on_all_three_paths(prediction_type):
    """Displacement tracks with their own prediction type and x0 clip: the fast path, the reference
    loop and diffusers' DDIMScheduler (one per modality, configured with that type) agree."""
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(prediction_type=prediction_type, track_coordinates="displacement", clip_track=2.0)
    model = JOPATWorldModel(cfg).eval()
    model.load_state_dict(_model("joint").state_dict())
    px = _pixels()
    ref = model.predict(px, generator=torch.Generator().manual_seed(3))
    fast = model.predict(px, generator=torch.Generator().manual_seed(3), fast=True)
    uwm = ReferenceSampler(model).predict(px, generator=torch.Generator().manual_seed(3))
    _assert_same(ref, fast)
    _assert_same(ref, uwm)

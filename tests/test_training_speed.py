"""The step-speed options of train() (TrainConfig.precision, adamw_impl, compile) and the
sync-free checks: the fp32 path keeps its numbers, bf16 stays close, bad settings are named."""

import math

import pytest
import torch
import torch.nn.functional as F

from jopat_rl import JOPATConfig
from jopat_rl.data.synthetic import make_synthetic_batch
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.modules.joint_dit import attention
from jopat_rl.objectives import JOPATLoss
from jopat_rl.training import EMA, TrainConfig, make_lr_schedule, seed_everything, train
from jopat_rl.training.speed import autocast_dtype, native_bf16
from jopat_rl.training.trainer import step_scalars
from jopat_rl.validation import check_finite

STEPS = 4


pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg():
    return JOPATConfig.tiny(depth=1)


def _batch(cfg, b=4):
    return make_synthetic_batch(cfg, b, seed=0, action_free=torch.arange(b) % 2 == 1)


def _losses(tmp_path, **options):
    cfg = _cfg()
    torch.manual_seed(0)
    model = JOPATWorldModel(cfg)
    batch = _batch(cfg)
    tc = TrainConfig(steps=STEPS, warmup_steps=1, **options)
    res = train(model, lambda: batch, tc, tmp_path / "_".join(f"{k}-{v}" for k, v in options.items()), progress=False)
    return [row["loss"] for row in res.history], model


def _reference_losses(tc: TrainConfig):
    """The loop train() ran before the speed options, written out: for-loop AdamW, no autocast."""
    cfg = _cfg()
    torch.manual_seed(0)
    model = JOPATWorldModel(cfg).train()
    batch = _batch(cfg)
    seed_everything(tc.seed)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay, betas=tc.betas, foreach=False)
    sched = make_lr_schedule(opt, tc.schedule, tc.warmup_steps, tc.steps, tc.min_lr_ratio)
    loss, losses = JOPATLoss(model), []
    for _ in range(tc.steps):
        total = sum(v for k, v in loss(batch).items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
        opt.step()
        sched.step()
        losses.append(float(total.detach()))
    return losses


def test_bad_speed_settings_are_refused_naming_the_field():
    for field, value in (("precision", "fp16"), ("adamw_impl", "apex"), ("compile", "yes")):
        with pytest.raises(ValueError, match=rf"{field}='?{value}'? must be"):
            TrainConfig(**{field: value}).validate()
    with pytest.raises(ValueError, match="unknown settings"):
        TrainConfig.from_mapping({"precison": "bf16"})


def test_precision_resolves_per_device():
    cpu = torch.device("cpu")
    assert autocast_dtype("fp32", cpu) is None and autocast_dtype("bf16", cpu) is torch.bfloat16
    assert autocast_dtype("auto", cpu) is (torch.bfloat16 if native_bf16(cpu) else None)
    with pytest.raises(ValueError, match="precision='half'"):
        autocast_dtype("half", cpu)


def test_fp32_for_loop_and_foreach_adamw_give_the_loop_of_before_bitwise(tmp_path):
    expected = _reference_losses(TrainConfig(steps=STEPS, warmup_steps=1))
    assert _losses(tmp_path, adamw_impl="for_loop")[0] == expected
    assert _losses(tmp_path, adamw_impl="foreach")[0] == expected


def test_fused_adamw_default_agrees_to_float_rounding(tmp_path):
    assert TrainConfig().adamw_impl == "fused" and TrainConfig().precision == "fp32"
    expected = _reference_losses(TrainConfig(steps=STEPS, warmup_steps=1))
    got, _ = _losses(tmp_path)
    assert got == pytest.approx(expected, rel=1e-6)


def test_bf16_training_stays_close_to_fp32(tmp_path):
    fp32, _ = _losses(tmp_path, precision="fp32")
    bf16, _ = _losses(tmp_path, precision="bf16")
    assert all(math.isfinite(x) for x in bf16)
    assert bf16 == pytest.approx(fp32, rel=2e-2)


def test_bf16_loss_and_gradients_are_close_to_fp32():
    cfg = _cfg()
    torch.manual_seed(0)
    model = JOPATWorldModel(cfg).train()
    with torch.no_grad():  # the zero-initialised heads would make the loss independent of the network
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    loss, batch = JOPATLoss(model), _batch(cfg)
    results = []
    for dtype in (None, torch.bfloat16):
        torch.manual_seed(1)
        model.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype is not None):
            total = sum(v for k, v in loss(batch).items() if k.startswith("loss_"))
        total.backward()
        grad = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        results.append((float(total), grad))
    (l32, g32), (l16, g16) = results
    assert l16 == pytest.approx(l32, rel=2e-2)
    assert F.cosine_similarity(g32, g16, dim=0) > 0.99


def test_attention_runs_bf16_training_in_fp32_and_inference_in_bf16():
    q, k, v = (torch.randn(2, 4, 9, 8, dtype=torch.bfloat16) for _ in range(3))
    assert torch.equal(attention(q, k, v), F.scaled_dot_product_attention(q, k, v))
    qg = q.clone().requires_grad_()
    out = attention(qg, k, v)
    assert out.dtype == torch.bfloat16
    assert torch.equal(out, F.scaled_dot_product_attention(q.float(), k.float(), v.float()).bfloat16())
    out.float().sum().backward()
    assert qg.grad is not None and qg.grad.dtype == torch.bfloat16


def test_foreach_ema_update_is_bitwise_the_per_tensor_lerp():
    torch.manual_seed(0)
    model = JOPATWorldModel(_cfg())
    ema = EMA(model, decay=0.9)
    reference = {n: p.detach().clone() for n, p in ema.module.named_parameters()}
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p))
    ema.update(model)
    for n, p in model.named_parameters():
        reference[n].lerp_(p.detach(), 1.0 - 0.1)  # the first update's decay, ema_decay_at(0, 0.9)
        assert torch.equal(dict(ema.module.named_parameters())[n], reference[n]), n


def test_check_finite_valid_mask_checks_only_the_valid_rows_with_the_same_message():
    x = torch.zeros(3, 2, 2)
    x[1, 0, 0] = float("nan")
    valid = torch.tensor([True, False, True])
    check_finite("action_chunk", x, valid=valid)  # the NaN is in an invalid (action-free) row
    x[2, 1, 1] = float("inf")
    with pytest.raises(ValueError) as masked:
        check_finite("action_chunk", x, valid=valid)
    with pytest.raises(ValueError) as indexed:
        check_finite("action_chunk", x[valid])
    assert str(masked.value) == str(indexed.value) == \
        "key 'action_chunk': 1 of 8 values are NaN or inf (shape [2, 2, 2])"


def test_step_scalars_are_the_floats_of_each_value():
    total = torch.tensor(1.25)
    terms = {"loss_a": torch.tensor(0.3, dtype=torch.bfloat16), "acc": torch.tensor(0.7)}
    assert step_scalars(total, terms) == {"loss": 1.25, "loss_a": float(terms["loss_a"]), "acc": float(terms["acc"])}


@pytest.mark.slow  # torch.compile of the DiT: ~20-40 s on a 2-core CPU
def test_compile_path_trains_and_gives_the_eager_forward_back(tmp_path):
    eager, _ = _losses(tmp_path, precision="fp32")
    compiled, model = _losses(tmp_path, precision="fp32", compile=True)
    assert "forward" not in vars(model.dit)  # sampling afterwards runs the eager DiT
    assert compiled == pytest.approx(eager, rel=1e-3)

"""EMA, LR schedules, atomic rotating checkpoints and the checkpoint contents."""

import json
import math

import pytest
import torch

from jopat_rl import JOPATConfig
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.training import (
    EMA,
    CheckpointManager,
    TrainConfig,
    ema_decay_at,
    load_world_model,
    lr_multiplier,
    make_lr_schedule,
)
from jopat_rl.training.trainer import train
from recipes.common.builders import make_synthetic_sampler

pytestmark = pytest.mark.usefixtures("one_thread")


def test_ema_warmup_and_average():
    assert ema_decay_at(0, 0.999) == pytest.approx(0.1)
    assert ema_decay_at(10**6, 0.999) == 0.999
    net = torch.nn.Linear(1, 1, bias=False)
    net.register_buffer("stat", torch.zeros(1))
    with torch.no_grad():
        net.weight.fill_(0.0)
    ema = EMA(net, decay=0.5)
    with torch.no_grad():
        net.weight.fill_(1.0)
        net.stat.fill_(3.0)
    ema.update(net)  # decay_0 = min(0.5, 0.1) = 0.1
    assert ema.module.weight.item() == pytest.approx(0.9)
    assert ema.module.stat.item() == 3.0  # buffers (normaliser stats) are copied
    assert not any(p.requires_grad for p in ema.module.parameters())
    with pytest.raises(ValueError, match="decay"):
        EMA(net, decay=1.0)


def test_lr_schedules():
    assert [lr_multiplier(s, "constant", 4, 100) for s in (0, 3, 4, 99)] == [0.25, 1.0, 1.0, 1.0]
    assert lr_multiplier(4, "cosine", 4, 104) == pytest.approx(1.0)
    assert lr_multiplier(54, "cosine", 4, 104) == pytest.approx(0.5)
    assert lr_multiplier(104, "cosine", 4, 104, min_ratio=0.1) == pytest.approx(0.1)
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=2.0)
    sched = make_lr_schedule(opt, "cosine", 2, 10)
    lrs = []
    for _ in range(10):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1.0) and lrs[1] == pytest.approx(2.0) and lrs[-1] < 0.1
    with pytest.raises(ValueError, match="one of"):
        make_lr_schedule(opt, "linear")


def test_checkpoint_atomic_rotation_and_contents(tmp_path):
    cfg = JOPATConfig.tiny(depth=1)
    torch.manual_seed(0)
    model = JOPATWorldModel(cfg)
    model.action_norm.set_stats(-2 * torch.ones(4), 3 * torch.ones(4))
    opt = torch.optim.AdamW(model.parameters())
    sched = make_lr_schedule(opt, "cosine", 1, 10)
    ema = EMA(model, 0.9)
    mgr = CheckpointManager(tmp_path, keep_last=2)
    (tmp_path / ".ckpt_00000009.pt.abc.tmp").write_bytes(b"partial write of a killed run")
    for step in (1, 2, 3):
        mgr.save(step, model, opt, sched, ema, recipe_config={"a": 1}, extra={"history": [step]})
    assert [p.name for p in mgr.checkpoints()] == ["ckpt_00000002.pt", "ckpt_00000003.pt"]
    assert not list(tmp_path.glob("*.tmp"))
    payload = torch.load(mgr.latest(), weights_only=True)
    assert set(payload) >= {"model", "ema", "optimizer", "lr_schedule", "rng", "config", "step", "recipe_config"}
    assert set(payload["rng"]) >= {"python", "numpy", "torch"}
    assert payload["step"] == 3 and payload["extra"]["history"] == [3]
    assert torch.equal(payload["model"]["action_norm.scale"], torch.full((4,), 2.5))
    loaded = load_world_model(mgr.latest())
    assert torch.equal(loaded.action_norm.loc, model.action_norm.loc)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        CheckpointManager(tmp_path / "empty").load()


def test_train_config_validation():
    with pytest.raises(ValueError, match="schedule"):
        TrainConfig(schedule="linear").validate()
    with pytest.raises(ValueError, match="unknown settings"):
        TrainConfig.from_mapping({"stepz": 3})


def test_train_loop_learns_and_writes_checkpoint(tmp_path):
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(depth=1)
    model = JOPATWorldModel(cfg)
    sample = make_synthetic_sampler(cfg, 4, 4)
    model.action_norm.fit(sample.data["action_chunk"])
    res = train(model, sample, TrainConfig(steps=20, lr=2e-3, warmup_steps=5, ema_decay=0.9), tmp_path,
                progress=False)
    first = sum(r["loss"] for r in res.history[:5]) / 5
    last = sum(r["loss"] for r in res.history[-5:]) / 5
    assert last < first and math.isfinite(last)
    assert res.checkpoint.name == "ckpt_00000020.pt"
    # a second call resumes from the final checkpoint and does no extra step
    res2 = train(model, sample, TrainConfig(steps=20, lr=2e-3, warmup_steps=5, ema_decay=0.9), tmp_path,
                 progress=False)
    assert res2.resumed_from == 20 and len(res2.history) == 20


def test_train_refuses_a_batch_of_another_size_than_batch_size(tmp_path):
    cfg = JOPATConfig.tiny(depth=1)
    model = JOPATWorldModel(cfg)
    sample = make_synthetic_sampler(cfg, 4, 3)
    with pytest.raises(ValueError, match=r"\[train\] step 0: the sampler returned 3 samples, but the per-process "
                                         r"micro-batch is 4 \(batch_size=4 global"):
        train(model, sample, TrainConfig(steps=2, batch_size=4), tmp_path, progress=False)
    assert sample(batch_size=4).batch_size == (4,)  # the recipes ask the sampler for the stage's batch


def test_loss_history_reads_as_rows_and_round_trips_old_and_new_checkpoint_formats():
    from jopat_rl.training.history import LossHistory

    rows = [{"step": 1, "loss": 3.0}, {"step": 2, "loss": 2.0, "loss_track": 0.5}, {"step": 3, "loss": 1.0}]
    h = LossHistory(rows)
    assert len(h) == 3 and h[0] == {"step": 1, "loss": 3.0} and isinstance(h[0]["step"], int)
    assert h[1] == rows[1] and h[-1]["loss"] == 1.0 and math.isnan(h[-1]["loss_track"])
    assert [r["step"] for r in h[1:]] == [2, 3] and [r["loss"] for r in h] == [3.0, 2.0, 1.0]
    with pytest.raises(IndexError):
        h[3]
    # the checkpoint format (compared as JSON: NaN != NaN)
    assert json.dumps(LossHistory.from_state(h.state()).to_list()) == json.dumps(h.to_list())
    assert LossHistory.from_state(rows[:2]).to_list() == rows[:2]  # older checkpoints: a list of dicts
    big = LossHistory({"step": i, "loss": 1.0, "lr": 0.1, "grad_norm": 1.0} for i in range(10_000))
    assert sum(c.buffer_info()[1] * c.itemsize for c in big._cols.values()) == 10_000 * 4 * 8


def test_batch_to_device_moves_a_batch_and_keeps_one_already_there():
    from tensordict import TensorDict

    from jopat_rl.training.trainer import batch_to_device

    td = TensorDict({"x": torch.zeros(2, 3), "y": {"z": torch.ones(2)}}, batch_size=[2], device="cpu")
    assert batch_to_device(td, torch.device("cpu")) is td  # no copy, no new tensordict per step
    moved = batch_to_device(td, torch.device("meta"))  # a second device that needs no GPU
    assert moved.device == torch.device("meta") and moved["y", "z"].device == torch.device("meta")


def test_bf16_choice_on_cuda_without_a_gpu(monkeypatch):
    """``auto`` is bf16 on GPUs that compute it natively (capability >= 8.0) and fp32 on the ones that
    only emulate it; ``bf16`` works on both and is refused, naming the GPU, where torch has none."""
    from jopat_rl.training.speed import autocast_dtype, native_bf16

    cuda = torch.device("cuda", 0)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda d=None: "Fake GPU")
    for native, emulated, auto in ((True, True, torch.bfloat16), (False, True, None)):
        monkeypatch.setattr(torch.cuda, "is_bf16_supported",
                            lambda including_emulation=True, n=native, e=emulated: n or (including_emulation and e))
        assert native_bf16(cuda) is native
        assert autocast_dtype("auto", cuda) is auto
        assert autocast_dtype("bf16", cuda) is torch.bfloat16
        assert autocast_dtype("fp32", cuda) is None
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: False)
    assert autocast_dtype("auto", cuda) is None
    with pytest.raises(ValueError, match=r"precision='bf16' on cuda:0: the GPU Fake GPU has no bf16; use precision=fp32"):
        autocast_dtype("bf16", cuda)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_train_on_cuda_keeps_everything_on_the_model_device(tmp_path):
    """Runs wherever a GPU exists: CPU batches in, the model, EMA and AdamW state on the GPU, bf16 autocast."""
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(depth=1)
    model = JOPATWorldModel(cfg).cuda()
    precision = "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    tc = TrainConfig(steps=3, batch_size=4, grad_accumulation=2, precision=precision, warmup_steps=1)
    sample = make_synthetic_sampler(cfg, 8, tc.micro_batch_size())  # CPU batches: train() moves them
    model.action_norm.fit(sample.data["action_chunk"].cuda())
    res = train(model, sample, tc, tmp_path, progress=False)
    assert all(math.isfinite(r["loss"]) for r in res.history) and res.checkpoint.name == "ckpt_00000003.pt"
    assert {p.device.type for p in res.ema.module.parameters()} == {"cuda"}
    # resumes onto the GPU (optimizer state follows the parameters), now with precision auto
    res2 = train(model, sample, TrainConfig(steps=4, batch_size=4, grad_accumulation=2, precision="auto",
                                            warmup_steps=1), tmp_path, progress=False)
    assert res2.resumed_from == 3 and len(res2.history) == 4 and math.isfinite(res2.history[-1]["loss"])

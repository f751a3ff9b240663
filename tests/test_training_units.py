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
    payload = torch.load(mgr.latest(), weights_only=False)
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
    with pytest.raises(ValueError, match=r"\[train\] step 0: the sampler returned 3 samples, but batch_size=4"):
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

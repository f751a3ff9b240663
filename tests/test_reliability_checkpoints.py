"""Checkpoints from another config, or truncated files, are refused whole, never half-loaded."""

import pytest
import torch

from jopat_rl import JOPATConfig
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.training.checkpoint import CheckpointManager, load_world_model


def _snapshot(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def _assert_untouched(model, before):
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), f"{k} was modified by a refused load"


def test_training_checkpoint_from_another_config_is_refused(tmp_path):
    torch.manual_seed(0)
    saved = JOPATWorldModel(JOPATConfig.tiny(hidden_dim=64, num_heads=4))
    manager = CheckpointManager(tmp_path / "ckpt")
    manager.save(10, saved)
    target = JOPATWorldModel(JOPATConfig.tiny())
    before = _snapshot(target)
    with pytest.raises(ValueError, match=r"another model config \(hidden_dim: checkpoint 64 vs model 128.*nothing was loaded"):
        manager.load(model=target, restore_rng=False)
    _assert_untouched(target, before)


def test_shape_mismatch_is_checked_before_any_weight_is_copied(tmp_path):
    saved = JOPATWorldModel(JOPATConfig.tiny(track_grid=(5, 5)))
    path = tmp_path / "model.pt"
    saved.save(path)
    payload = torch.load(path, weights_only=True)
    payload["config"] = JOPATConfig.tiny().to_dict()  # a lying config: the shapes must still be checked
    torch.save(payload, path)
    with pytest.raises(ValueError, match=r"weights do not match.*nothing was loaded"):
        JOPATWorldModel.load(path)


@pytest.mark.parametrize("keep", [0.0, 0.5, 0.97])
def test_truncated_checkpoints_are_refused(tmp_path, keep):
    model = JOPATWorldModel(JOPATConfig.tiny())
    path = tmp_path / "model.pt"
    model.save(path)
    manager = CheckpointManager(tmp_path / "ckpt")
    ckpt = manager.save(1, model)
    for p in (path, ckpt):
        data = p.read_bytes()
        p.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ValueError, match=r"model.pt \(\d+ bytes\) is truncated or corrupt"):
        JOPATWorldModel.load(path)
    with pytest.raises(ValueError, match="is truncated or corrupt"):
        load_world_model(ckpt)
    target = JOPATWorldModel(JOPATConfig.tiny())
    before = _snapshot(target)
    with pytest.raises(ValueError, match="is truncated or corrupt"):
        manager.load(ckpt, model=target, restore_rng=False)
    _assert_untouched(target, before)


def test_matching_checkpoint_still_loads(tmp_path):
    model = JOPATWorldModel(JOPATConfig.tiny())
    manager = CheckpointManager(tmp_path / "ckpt")
    manager.save(3, model)
    # Fields that do not change the weights may differ (e.g. fewer sampling steps when resuming).
    target = JOPATWorldModel(JOPATConfig.tiny(num_inference_steps=5))
    payload = manager.load(model=target, restore_rng=False)
    assert payload["step"] == 3
    for (k, a), b in zip(model.state_dict().items(), target.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)

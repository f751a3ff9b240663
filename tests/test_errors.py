"""Bad input fails early, naming the key, the expected shape and the shape found."""

import pytest
import torch
from tensordict import TensorDict

from jopat_rl import JOPATConfig
from jopat_rl.data.synthetic import make_synthetic_batch as make_batch
from jopat_rl.modules import JOPATWorldModel, make_jopat_policy
from jopat_rl.objectives import JOPATLoss


@pytest.fixture(scope="module")
def setup():
    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    return cfg, model, JOPATLoss(model)


def test_wrong_image_size(setup):
    cfg, _, loss = setup
    batch = make_batch(cfg, 2)
    batch["pixels_history"] = torch.zeros(2, 2, 3, 96, 96, dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"'pixels_history': expected shape \[B, 2, 3, 64, 64\], got \[2, 2, 3, 96, 96\]"):
        loss(batch)


def test_wrong_number_of_frames(setup):
    cfg, _, loss = setup
    batch = make_batch(cfg, 2)
    batch["pixels_history"] = torch.zeros(2, 3, 3, 64, 64, dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"'pixels_history': expected shape \[B, 2, 3, 64, 64\], got \[2, 3, 3, 64, 64\]"):
        loss(batch)


def test_track_grid_not_matching_config(setup):
    cfg, _, loss = setup
    batch = make_batch(cfg, 2)
    batch["tracks"] = torch.zeros(2, 19, 625, 2)
    batch["visibility"] = torch.ones(2, 19, 625, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"'tracks': expected shape \[B, 19, 100, 2\], got \[2, 19, 625, 2\]"):
        loss(batch)


def test_float_frames_are_refused(setup):
    cfg, _, loss = setup
    batch = make_batch(cfg, 2)
    batch["future_pixels"] = batch["future_pixels"].float()
    with pytest.raises(TypeError, match=r"'future_pixels': expected dtype torch.uint8"):
        loss(batch)


def test_nan_actions(setup):
    cfg, _, loss = setup
    batch = make_batch(cfg, 2)
    batch["action_chunk"][0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"'action_chunk': 1 of .* values are NaN or inf"):
        loss(batch)


def test_wrong_action_dim(setup):
    cfg, _, loss = setup
    batch = make_batch(cfg, 2)
    batch["action_chunk"] = torch.zeros(2, 19, 7)
    with pytest.raises(ValueError, match=r"'action_chunk': expected shape \[B, 19, 4\], got \[2, 19, 7\]"):
        loss(batch)


@pytest.mark.parametrize("key", ["pixels_history", "action_chunk", "tracks", "visibility"])
def test_missing_key(setup, key):
    cfg, _, loss = setup
    batch = make_batch(cfg, 2).exclude(key)
    with pytest.raises(KeyError, match=f"key '{key}' is missing"):
        loss(batch)


def test_missing_future_frames_names_both_options(setup):
    cfg, _, loss = setup
    batch = make_batch(cfg, 2).exclude("future_pixels")
    with pytest.raises(KeyError, match=r"'future_pixels' is missing.*or give future_latent"):
        loss(batch)


def test_policy_errors(setup):
    cfg, model, _ = setup
    policy = make_jopat_policy(model)
    td = TensorDict({"is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
    with pytest.raises(KeyError, match=r"'pixels_history' is missing.*make_policy_transforms"):
        policy(td)
    td["pixels_history"] = torch.zeros(1, 2, 3, 32, 32, dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"'pixels_history': expected shape \[1, 2, 3, 64, 64\].*got \[1, 2, 3, 32, 32\]"):
        policy(td)


def test_missing_state_when_configured():
    cfg = JOPATConfig.tiny(state_dim=3)
    loss = JOPATLoss(JOPATWorldModel(cfg))
    batch = make_batch(cfg, 2).exclude("state")
    with pytest.raises(KeyError, match="key 'state' is missing"):
        loss(batch)

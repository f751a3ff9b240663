"""The JOPAT policy in real TorchRL rollouts of a MuJoCo pixel env (Meta-World reach-v3 with
success termination off, so every chunk boundary is a replanning point).

The model is called once per ``replan_interval=8`` env steps: a forward hook on the
observation encoder (run exactly once per sampled chunk) counts the calls.
"""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from jopat_rl import JOPATConfig
from jopat_rl.envs import make_metaworld_env
from jopat_rl.modules import JOPATWorldModel, make_jopat_policy
from jopat_rl.transforms import make_policy_transforms


def make_env(cfg):
    base = make_metaworld_env("reach-v3", seed=0, image_size=cfg.image_size, terminate_on_success=False)
    return TransformedEnv(base, make_policy_transforms(cfg))


@pytest.fixture(scope="module")
def cfg_and_model():
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg).eval()
    model.action_norm.set_stats(-torch.ones(4), torch.ones(4))
    for p in model.action_head.parameters():  # non-trivial chunks
        torch.nn.init.normal_(p, std=0.5)
    return cfg, model


def _count_calls(model):
    calls = []
    handle = model.obs_encoder.register_forward_hook(lambda *a: calls.append(1))
    return calls, handle


def test_rollout_calls_model_once_per_8_steps(cfg_and_model):
    cfg, model = cfg_and_model
    env = make_env(cfg)
    policy = make_jopat_policy(model, return_predictions=True)
    calls, handle = _count_calls(model)
    try:
        td = env.rollout(24, policy, break_when_any_done=False)
    finally:
        handle.remove()
    assert td["pixels_history"].shape == (24, 2, 3, cfg.image_size, cfg.image_size)
    assert len(calls) == 3, f"expected one model call per 8 env steps, got {len(calls)} calls in 24 steps"
    # The executed actions are the first 8 of each chunk, in order.
    chunks = td["action_chunk"]
    for start in (0, 8, 16):
        torch.testing.assert_close(td["action"][start : start + 8], chunks[start, :8])
    assert td["pred_tracks"].shape == (24, 19, cfg.num_track_points, 2)
    assert td["pred_visibility"].shape == (24, 19, cfg.num_track_points)
    assert (td["action"].abs() <= 1.0 + 1e-5).all()  # clipped in normalised space


def test_collector_with_reset_replans_at_episode_start(cfg_and_model):
    cfg, model = cfg_and_model
    policy = make_jopat_policy(model)
    calls, handle = _count_calls(model)
    collector = Collector(lambda: make_env(cfg), policy, frames_per_batch=16, total_frames=32)
    calls.clear()  # the collector probes the policy once while it builds its specs
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
        handle.remove()
    data = torch.cat([b.reshape(-1) for b in batches])
    assert data.numel() == 32
    assert int(data["is_init"].sum()) == 1  # a single episode start
    assert len(calls) == 4, f"expected 4 model calls in 32 steps, got {len(calls)}"

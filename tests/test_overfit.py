"""Overfitting one fixed batch with the tiny preset: the loss falls, samples hit the targets.

Tolerances, for 10-step DDIM samples from the trained model:

* actions: a mean absolute error under 0.15 of the targets in the normalised [-1, 1] action range
  (7.5% of the range); a typical run reaches about 0.05;
* tracks: a mean error under 1 px (on the 64 px frame) on the points visible in the ground truth.
  The synthetic tracks move the whole grid at a per-sample velocity, up to 10 px over the horizon,
  so holding the points still scores several pixels.
"""

import math

import torch

from jopat_rl import JOPATConfig
from jopat_rl.data.synthetic import make_synthetic_batch
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.objectives import JOPATLoss

ACTION_TOLERANCE = 0.15
TRACK_TOLERANCE_PX = 1.0
STEPS = 1000


def test_overfit_fixed_batch():
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    batch = make_synthetic_batch(cfg, 4, seed=0)
    model.action_norm.fit(batch["action_chunk"])
    loss_fn = JOPATLoss(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    # 50 warm-up steps, then cosine decay: the decay is what makes the samples precise.
    schedule = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * s / STEPS))
    )
    history, vis_acc = [], []
    for _ in range(STEPS):
        out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        schedule.step()
        history.append(total.item())
        vis_acc.append(out["visibility_accuracy"].item())
    # Diffusion losses are noisy (random timesteps): compare window means.
    first, last = sum(history[:10]) / 10, sum(history[-100:]) / 100
    assert last < first / 10, f"loss fell only {first / last:.1f}x ({first:.3f} -> {last:.3f})"
    assert sum(vis_acc[-100:]) / 100 > 0.95

    model.eval()
    sample = model.predict(batch["pixels_history"], generator=torch.Generator().manual_seed(0))
    normalised_error = (
        model.action_norm.normalize(sample["action"]) - model.action_norm.normalize(batch["action_chunk"])
    ).abs()
    assert normalised_error.mean() < ACTION_TOLERANCE, f"mean abs action error {normalised_error.mean():.3f}"
    sampled_vis = ((sample["visibility"] > 0) == batch["visibility"]).float().mean()
    assert sampled_vis > 0.95, f"visibility accuracy of the sampled tracks {sampled_vis:.3f}"
    visible = batch["visibility"]
    track_error = (sample["track"] - batch["tracks"]).norm(dim=-1)[visible].mean()
    still = batch["tracks"][:, :1].expand_as(batch["tracks"])  # the first step held: a no-motion guess
    assert (still - batch["tracks"]).norm(dim=-1)[visible].mean() > 3 * TRACK_TOLERANCE_PX  # the test can fail
    assert track_error < TRACK_TOLERANCE_PX, f"mean sampled-track error on visible points {track_error:.2f} px"

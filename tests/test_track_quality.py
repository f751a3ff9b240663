"""Sampled-track metrics (jopat_rl.evaluation.track_quality): hand-computed references, no-motion guess."""

import math

import pytest
import torch
from tensordict import TensorDict

from jopat_rl import JOPATConfig
from jopat_rl.evaluation import no_motion_tracks, sampled_track_metrics, score_tracks
from jopat_rl.tracks.grid import query_grid

S = 64  # frame size: TAP-Vid's 1..16 px at 256x256 are 0.25..4 px here
THR = [0.25, 0.5, 1.0, 2.0, 4.0]


pytestmark = pytest.mark.usefixtures("one_thread")


def _gt(B=2, H=4, N=3):
    """GT moving 1 px/step down; point 2 occluded at steps 1-2 of window 0; step 3 of window 1 past the end."""
    base = torch.tensor([[10.0, 10.0], [30.0, 20.0], [50.0, 40.0]])[:N]
    gt = base.expand(B, H, N, 2).clone()
    gt[..., 1] += torch.arange(1, H + 1).view(1, H, 1).float()
    vis = torch.ones(B, H, N, dtype=torch.bool)
    vis[0, 1:3, 2] = False
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[1, 3] = False
    return gt, vis, mask


def test_perfect_prediction_scores_zero_error_and_full_accuracy():
    gt, vis, mask = _gt()
    m = score_tracks(gt, vis, gt, vis, mask, image_size=S)
    assert m["error_px"] == 0.0 and m["error_px_per_step"] == [0.0] * 4
    assert m["average_position_accuracy"] == 1.0
    assert m["occlusion_accuracy"] == 1.0 and m["average_jaccard"] == 1.0
    assert m["motion_px"] == pytest.approx(1.0)  # the GT's own 1 px/step


def test_known_offset_matches_a_hand_computed_reference():
    gt, vis, mask = _gt()
    B, H, N = vis.shape
    off = [0.3, 0.7, 1.5, 3.0]  # x offset per step: under/over the 0.25..4 px thresholds
    pred = gt.clone()
    for k in range(H):
        pred[:, k, :, 0] += off[k]
    pred[0, 1, 2] += 500.0  # an occluded point: not in the position metrics
    pred_vis = vis.clone()
    pred_vis[1, 0, 0] = False  # one visibility mistake, on a GT-visible point
    m = score_tracks(pred, pred_vis, gt, vis, mask, image_size=S)

    # the reference, point by point in plain Python
    scored = [(b, k, n) for b in range(B) for k in range(H) for n in range(N) if mask[b, k] and vis[b, k, n]]
    assert m["error_px"] == pytest.approx(sum(off[k] for _, k, _ in scored) / len(scored), abs=1e-5)
    for k in range(H):
        pts = [p for p in scored if p[1] == k]
        assert m["error_px_per_step"][k] == pytest.approx(off[k], abs=1e-5)  # float32 pixels
        assert len(pts) == {0: 6, 1: 5, 2: 5, 3: 3}[k]
    accs, jacs = [], []
    for d in THR:
        acc_b, jac_b = [], []
        for b in range(B):
            evald = [(k, n) for k in range(H) for n in range(N) if mask[b, k]]
            visible = [(k, n) for k, n in evald if vis[b, k, n]]
            within = [(k, n) for k, n in visible if off[k] < d]
            tp = [(k, n) for k, n in within if pred_vis[b, k, n]]
            fp = sum(bool(pred_vis[b, k, n]) for k, n in evald) - len(tp)
            acc_b.append(len(within) / len(visible))
            jac_b.append(len(tp) / (len(tp) + (len(visible) - len(tp)) + fp))
        accs.append(sum(acc_b) / B)
        jacs.append(sum(jac_b) / B)
        assert m[f"position_accuracy_{int(d * 256 / S)}"] == pytest.approx(accs[-1])
    assert m["average_position_accuracy"] == pytest.approx(sum(accs) / len(accs))
    assert m["average_jaccard"] == pytest.approx(sum(jacs) / len(jacs))
    oa = [sum(bool(pred_vis[b, k, n] == vis[b, k, n]) for k in range(H) for n in range(N) if mask[b, k])
          / (N * int(mask[b].sum())) for b in range(B)]
    assert m["occlusion_accuracy"] == pytest.approx(sum(oa) / B)
    # step-to-step motion over points GT-visible at both steps: GT 1 px down, prediction also the x-offset change
    pairs = [(b, k, n) for b, k, n in scored if (b, k - 1, n) in scored]
    want = sum(math.hypot(off[k] - off[k - 1], 1.0) for _, k, _ in pairs) / len(pairs)
    assert m["motion_px"] == pytest.approx(want, rel=1e-5)


def test_without_visibility_only_position_metrics_and_shapes_are_checked():
    gt, vis, mask = _gt()
    m = score_tracks(gt + 0.1, None, gt, vis, mask, image_size=S)
    assert "occlusion_accuracy" not in m and "average_jaccard" not in m
    assert m["error_px"] == pytest.approx(0.1 * math.sqrt(2), rel=1e-5)
    with pytest.raises(ValueError, match="track_mask"):
        score_tracks(gt, vis, gt, vis, mask[:, :2], image_size=S)
    with pytest.raises(ValueError, match="tracks"):
        score_tracks(gt[:, :2], vis, gt, vis, image_size=S)


def test_no_motion_tracks_repeat_the_query_points():
    q = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    tracks, vis = no_motion_tracks(q, horizon=3, batch=2)
    assert tracks.shape == (2, 3, 2, 2) and vis.shape == (2, 3, 2) and vis.all()
    assert torch.equal(tracks[1, 2], q) and torch.equal(tracks[0, 0], q)
    with pytest.raises(ValueError, match="batch"):
        no_motion_tracks(q, horizon=3)


def _windows(cfg, B=3, v=(0.5, -0.25)):
    """Windows whose GT tracks leave the default query grid at ``v`` px per step."""
    H, g = cfg.track_horizon, cfg.track_grid[0]
    q = query_grid(cfg.image_size, cfg.image_size, g)
    steps = torch.arange(1, H + 1).float().view(1, H, 1, 1)
    tracks = q.expand(B, H, g * g, 2) + torch.tensor(v) * steps
    vis = torch.ones(B, H, g * g, dtype=torch.bool)
    vis[:, :, : g * g // 4] = False
    px = torch.randint(0, 256, (B, cfg.obs_history, 3, cfg.image_size, cfg.image_size), dtype=torch.uint8,
                       generator=torch.Generator().manual_seed(0))
    return TensorDict({"pixels_history": px, "tracks": tracks, "visibility": vis,
                       "track_mask": torch.ones(B, H, dtype=torch.bool)}, [B])


@pytest.fixture(scope="module")
def tiny_model():
    from jopat_rl.modules import JOPATWorldModel

    torch.manual_seed(0)
    return JOPATWorldModel(JOPATConfig.tiny(depth=1))


def test_sampled_metrics_score_the_model_and_the_no_motion_reference(tiny_model):
    cfg = tiny_model.cfg
    win = _windows(cfg)
    tiny_model.train()
    out = sampled_track_metrics(tiny_model, win, num_samples=2, generator=torch.Generator().manual_seed(0),
                                batch_size=2)
    assert (out["windows"], out["num_samples"], out["horizon"], out["points"]) == (3, 2, 19, 100)
    assert out["thresholds_px"] == THR and out["visibility"]
    # no-motion: step k (frame t+k) is k * |v| px from its query point; GT motion |v| px/step
    speed = math.hypot(0.5, 0.25)
    nm = out["no_motion"]
    assert nm["error_px_per_step"] == pytest.approx([k * speed for k in range(1, 20)], rel=1e-5)
    assert nm["error_px"] == pytest.approx(10 * speed, rel=1e-5)
    assert nm["occlusion_accuracy"] == pytest.approx(0.75) and "motion_px" not in nm
    assert out["gt_motion_px"] == pytest.approx(speed, rel=1e-5)
    assert tiny_model.training  # sampled in eval mode, the caller's mode restored
    # the model's score is score_tracks of its own samples (same generator: same samples)
    tiny_model.eval()
    g = torch.Generator().manual_seed(0)
    preds = [tiny_model.predict(win["pixels_history"][i:i + 2], generator=g) for _ in range(2) for i in (0, 2)]
    tr = torch.cat([p["track"] for p in preds])
    pv = torch.cat([p["visibility"] for p in preds]) > 0
    ref = score_tracks(tr, pv, win["tracks"].repeat(2, 1, 1, 1), win["visibility"].repeat(2, 1, 1), image_size=S)
    assert out["model"].pop("error_px_per_step") == pytest.approx(ref.pop("error_px_per_step"))
    assert out["model"] == pytest.approx(ref)


def test_sampled_metrics_without_visibility_or_tracks():
    from jopat_rl.modules import JOPATWorldModel

    nv = JOPATWorldModel(JOPATConfig.tiny(depth=1, variant="no_visibility"))
    out = sampled_track_metrics(nv, _windows(nv.cfg, B=1), generator=torch.Generator().manual_seed(0))
    assert not out["visibility"] and "occlusion_accuracy" not in out["model"]
    assert "average_jaccard" not in out["no_motion"] and "average_position_accuracy" in out["model"]
    with pytest.raises(ValueError, match="no tracks"):
        sampled_track_metrics(JOPATWorldModel(JOPATConfig.tiny(depth=1, variant="action_only")), _windows(nv.cfg))


def test_docstring_examples_run():
    import doctest

    import jopat_rl.evaluation.track_quality as mod

    res = doctest.testmod(mod)
    assert res.attempted > 0 and res.failed == 0


def test_summary_line_and_report_table():
    from jopat_rl.evaluation import format_track_metrics
    from recipes.common.report import track_table
    from recipes.common.stages import track_summary

    gt, vis, mask = _gt()
    score = score_tracks(gt + torch.tensor([3.0, 0.0]), vis, gt, vis, mask, image_size=S)
    ref = score_tracks(gt, vis, gt, vis, mask, image_size=S)
    m = {"windows": 2, "model": score, "no_motion": ref, "gt_motion_px": 1.0}
    line = format_track_metrics(m)
    assert line.startswith("error 3.00 px (no-motion 0.00 px), δ_avg 0.20 (no-motion 1.00), OA 1.00, AJ 0.20")  # 3 px < 4 px only
    assert track_summary(m).startswith("tracks (held-out, 2 windows): error 3.00 px")
    assert track_summary(None).startswith("tracks: none")
    table = track_table({"joint": m, "action_only": None})
    assert "| joint | 2 | 3.00 | 0.20 | 1.00 | 0.20 |" in table and "| action_only | no tracks |" in table

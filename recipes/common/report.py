"""Run-directory artefacts, readable without a notebook: ``metrics.json``, loss curves (PNG),
the success-rate table (Markdown) with the sampled-track metrics, predicted-vs-ground-truth tracks
with visibility (PNG), the per-horizon-step track error (PNG) and a rollout video (mp4)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from jopat_rl.atomic import atomic_write_text
from jopat_rl.devices import make_generator, module_device
from jopat_rl.evaluation.tables import markdown_table

__all__ = ["write_json", "plot_loss_curves", "success_table", "plot_track_overlay", "record_rollout_video",
           "track_table", "plot_track_error"]


def _subplots(nrows: int, ncols: int, figsize, **kwargs):
    """A figure and its axes without pyplot: ``Figure`` draws on its own Agg canvas, so the
    caller's matplotlib backend is never switched and no global figure state is kept."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def write_json(path: str | os.PathLike, data) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=1, default=_default))


def _default(o):
    if isinstance(o, (np.integer, np.floating)):
        return o.item()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def _smooth(y: Sequence[float], k: int) -> np.ndarray:
    y = np.asarray(y, dtype=float)
    if k <= 1 or len(y) < k:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = (c[k:] - c[:-k]) / k
    return np.concatenate([y[: k - 1], out])


def plot_loss_curves(histories: Mapping[str, list[dict]], path: str | os.PathLike, title: str = "JOPAT training") -> Path:
    """One panel per stage: total loss and each ``loss_*`` term (moving average over 20 steps)."""
    stages = [(n, h) for n, h in histories.items() if h]
    fig, axes = _subplots(1, max(1, len(stages)), figsize=(5.5 * max(1, len(stages)), 3.6), squeeze=False)
    for ax, (name, hist) in zip(axes[0], stages):
        steps = [r["step"] for r in hist]
        for key in ("loss", "loss_action", "loss_latent", "loss_track", "loss_visibility"):
            if key in hist[0]:
                ax.plot(steps, _smooth([r[key] for r in hist], 20), label=key, lw=1.6 if key == "loss" else 1.0)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title(name)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)


def success_table(rows: Mapping[str, object]) -> str:
    """Markdown table of :class:`~jopat_rl.evaluation.TaskResult` rows keyed by policy name."""
    body = [[name, r.task, f"{100 * r.success_rate:.1f}", f"[{100 * r.ci95[0]:.1f}, {100 * r.ci95[1]:.1f}]",
             f"{r.successes}/{r.episodes}", f"{r.mean_length:.1f}"] for name, r in rows.items()]
    return markdown_table(["Policy", "Task", "SR (%)", "95% Wilson CI (%)", "Successes", "Mean length"], body, left=2)


def _num(v, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def track_table(rows: Mapping[str, Mapping | None]) -> str:
    """Markdown table of :func:`~jopat_rl.evaluation.sampled_track_metrics` results keyed by model name:
    a row per model and one for its no-motion reference; ``-`` where a metric does not apply (no
    visibility head) and "no tracks" for a ``None`` entry (a variant without tracks)."""
    body = []
    for name, m in rows.items():
        if m is None:
            body.append([name, "no tracks", *["-"] * 5])
            continue
        for label, sc, motion in ((name, m["model"], m["model"]["motion_px"]),
                                  (f"{name}: no-motion reference", m["no_motion"], 0.0)):
            body.append([label, m["windows"], _num(sc["error_px"]), _num(sc["average_position_accuracy"]),
                         _num(sc.get("occlusion_accuracy")), _num(sc.get("average_jaccard")), _num(motion)])
        body.append([f"{name}: ground truth", m["windows"], *["-"] * 4, _num(m["gt_motion_px"])])
    return markdown_table(["Tracks", "Windows", "Error (px)", "δ_avg", "OA", "AJ", "Motion (px/step)"], body)


def plot_track_error(track_metrics: Mapping, path: str | os.PathLike, title: str = "held-out tracks") -> Path:
    """Mean pixel error on GT-visible points per horizon step: the model and the no-motion reference."""
    fig, axes = _subplots(1, 1, figsize=(5.5, 3.4), squeeze=False)
    ax = axes[0, 0]
    for label, key, style in (("JOPAT (sampled)", "model", "-o"), ("no-motion reference", "no_motion", "--")):
        err = [np.nan if e is None else e for e in track_metrics[key]["error_px_per_step"]]
        ax.plot(np.arange(1, len(err) + 1), err, style, ms=3, label=label)
    if all(e is None or e > 0 for key in ("model", "no_motion") for e in track_metrics[key]["error_px_per_step"]):
        ax.set_yscale("log")  # the model's and the no-motion error can lie orders of magnitude apart
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_xlabel("horizon step k (frame t+k)")
    ax.set_ylabel("error on GT-visible points (px)")
    ax.set_title(f"{title}, {track_metrics['windows']} windows", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)


@torch.no_grad()
def plot_track_overlay(model, window, path: str | os.PathLike, seed: int = 0,
                       title: str = "held-out frame") -> Path | None:
    """Predicted tracks (sampled with the model, 10 DDIM steps) over the ground-truth tracks of
    ``window`` on its reference frame ``o_t``. Ground truth: green, filled where visible, hollow
    where occluded / out of frame; prediction: orange, filled where the predicted visibility
    probability > 0.5, hollow otherwise. The prediction's title gives its error on the GT-visible
    points of the window (and δ_avg, visibility accuracy; :func:`~jopat_rl.evaluation.score_tracks`).
    Returns ``None`` for variants without tracks."""
    from jopat_rl.evaluation import score_tracks

    if not model.cfg.has_track:
        return None
    model.eval()
    frames = window["pixels_history"].unsqueeze(0)
    device = module_device(model)  # sample on the model's device, plot on the CPU
    out = model.predict(frames.to(device), generator=make_generator(device, seed))
    out = {k: v.cpu() for k, v in out.items()}
    pred = out["track"][0].numpy()  # [H_p, N, 2] pixels
    pvis = torch.sigmoid(out["visibility"][0]).numpy() > 0.5 if "visibility" in out else np.ones(pred.shape[:2], bool)
    gt = window["tracks"].numpy()
    gvis = window["visibility"].numpy()
    mask = window["track_mask"][None] if "track_mask" in window.keys() else None
    score = score_tracks(out["track"], torch.from_numpy(pvis)[None] if "visibility" in out else None,
                         window["tracks"][None], window["visibility"][None], mask, image_size=model.cfg.image_size)
    img = frames[0, -1].permute(1, 2, 0).numpy()  # upright: the env's own frames, as the model saw them
    S = img.shape[0]
    fig, axes = _subplots(1, 2, figsize=(9, 4.6))
    for ax, (name, tr, vis, col) in zip(axes, [("ground truth (sim)", gt, gvis, "tab:green"),
                                               ("JOPAT prediction", pred, pvis, "tab:orange")]):
        ax.imshow(img, extent=(-0.5, S - 0.5, S - 0.5, -0.5))
        for n in range(tr.shape[1]):
            ax.plot(tr[:, n, 0], tr[:, n, 1], "-", color=col, lw=0.6, alpha=0.7)
        last = tr[-1]
        ax.scatter(last[vis[-1], 0], last[vis[-1], 1], s=9, c=col, edgecolors="k", linewidths=0.3,
                   label="visible (end of horizon)")
        ax.scatter(last[~vis[-1], 0], last[~vis[-1], 1], s=9, facecolors="none", edgecolors=col, linewidths=0.8,
                   label="not visible")
        ax.set_xlim(-0.5, S - 0.5)
        ax.set_ylim(S - 0.5, -0.5)
        acc = ""
        if name.startswith("JOPAT"):
            acc = f": err {_num(score['error_px'], '.1f')} px, δ_avg {_num(score['average_position_accuracy'])}"
            if "occlusion_accuracy" in score:
                acc += f", vis. acc. {score['occlusion_accuracy']:.2f}"
        ax.set_title(name + acc, fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
        ax.axis("off")
    fig.suptitle(f"{title}: {tr.shape[0]}-step tracks of the {tr.shape[1]}-point grid", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def record_rollout_video(policy, env, path: str | os.PathLike, max_steps: int, fps: int = 20) -> dict:
    """Roll ``policy`` out once in ``env`` and write its frames, as the policy saw them, to ``path`` (mp4 via PyAV)."""
    from jopat_rl.loggers import MP4Logger

    td = env.rollout(max_steps, policy, break_when_any_done=True)
    frames = torch.cat([td["pixels"], td["next", "pixels"][-1:]])
    path = Path(path)
    logger = MP4Logger(path.stem, path.parent, fps=fps)
    logger.log_video(path.stem, frames.unsqueeze(0))
    success = bool(td["next", "success"].any())
    return {"path": str(path), "steps": int(td.batch_size[0]), "success": success}

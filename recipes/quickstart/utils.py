"""The config check, the data and the summary of the quickstart (thin wrappers over the package)."""

from __future__ import annotations

from recipes.common import checks, stages
from recipes.common.recipe_config import Checker


def validate(cfg) -> None:
    """Every check that can fail, before any simulator rollout or training step."""
    c = Checker(cfg, "recipes/quickstart/config.yaml")
    checks.check_common(c)
    checks.check_model(c)
    checks.check_data(c, need_demos=True, need_video=True)
    checks.check_stage(c, "pretrain")
    checks.check_stage(c, "finetune")
    c.number("finetune.demo_fraction", 0.0, 1.0, strict_min=True)
    checks.check_eval(c)
    c.raise_if_any()


def make_data(cfg):
    """Demonstrations and action-free videos, in buffers built for the larger of the two stages' batches."""
    bs = max(cfg.pretrain.batch_size, cfg.finetune.batch_size)
    return stages.make_data(cfg, batch_size=bs, progress=cfg.progress)


def finish(cfg, run_dir, metrics: dict, results: dict, logger, wall: float) -> dict:
    """``metrics.json`` with the wall time, the success rates logged, and the printed summary."""
    from recipes.common.report import write_json

    metrics["wall_time_s"] = round(wall, 1)
    write_json(run_dir / "metrics.json", metrics)
    if logger is not None:
        for name, r in results.items():
            logger.log_scalar(f"eval/success_rate/{name.split()[0].lower()}", r.success_rate, step=0)
    lines = [
        "",
        "=" * 78,
        f"JOPAT quickstart: {cfg.data.task}, held-out seeds {list(cfg.eval.seeds)}, "
        f"max {cfg.eval.max_steps} steps per episode",
        *stages.summary_lines(results),
        f"  {stages.track_summary(metrics['track_metrics'])}",
        f"  wall time {wall / 60:.1f} min; run dir {run_dir}/ (metrics.json, loss_curves.png, success_table.md, "
        f"tracks_heldout.png, track_error.png, rollout.mp4)",
        "=" * 78,
    ]
    print("\n".join(lines))
    return metrics

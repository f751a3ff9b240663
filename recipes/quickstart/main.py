"""JOPAT quickstart: collect -> ground-truth tracks -> pretrain on video -> finetune -> evaluate -> report.

    python -m recipes.quickstart.main                 # default config (wall times: docs/results.md)
    python -m recipes.quickstart.main --smoke         # whole pipeline in about a minute
    python -m recipes.quickstart.main finetune.steps=3000 eval.episodes=25 run_dir=runs/qs_long
"""

from __future__ import annotations

import time

from torchrl._utils import timeit

from recipes.common import cli


def run(cfg) -> dict:
    from recipes.common import stages
    from recipes.quickstart import utils

    utils.validate(cfg)  # config errors surface here, before any long work
    t_start = time.perf_counter()
    timeit.reset()
    stages.set_threads(cfg)
    run_dir = utils.make_run_dir(cfg)
    logger = utils.make_logger(cfg)

    print(f"[1/5] collecting {cfg.data.num_demos} expert demos of {cfg.data.task} and "
          f"{cfg.data.videos_per_task} action-free videos each of {list(cfg.data.video_tasks)}; [2/5] GT tracks")
    data = utils.make_data(cfg)
    print(f"      {data.info['demo_windows']} demo windows, {data.info['video_windows']} video windows, "
          f"{data.info['frames']} frames")
    print(f"[3/5] pretraining on action-free video ({cfg.pretrain.steps} steps), then finetuning on demos "
          f"({cfg.finetune.steps} steps)")
    pre = stages.pretrain(cfg, data, run_dir / "pretrain", logger=logger, progress=cfg.progress)
    ft = stages.finetune(cfg, data, run_dir / "finetune", init_from=pre.checkpoint, logger=logger,
                         progress=cfg.progress)
    model = ft.sampling_model
    print(f"[4/5] evaluating on held-out seeds {list(cfg.eval.seeds)} ({cfg.eval.episodes} episodes each)")
    jopat = stages.evaluate_model(cfg, model, progress=cfg.progress)
    expert, rnd = stages.baselines(cfg)
    results = {"JOPAT (tiny, EMA)": jopat, "scripted expert": expert, "random": rnd}
    print("[5/5] writing the report")
    metrics = stages.write_report(cfg, run_dir, model, results, {"pretrain": pre.history, "finetune": ft.history},
                                  extra={"data": data.info}, video=bool(cfg.eval.video))
    wall = time.perf_counter() - t_start
    metrics["wall_time_s"] = round(wall, 1)
    from recipes.common.report import write_json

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


if __name__ == "__main__":
    cli.main(run, __file__)

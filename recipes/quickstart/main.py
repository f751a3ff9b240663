"""JOPAT quickstart: collect -> ground-truth tracks -> pretrain on video -> finetune -> evaluate -> report.

    python -m recipes.quickstart.main                 # default config (its results: docs/results.md)
    python -m recipes.quickstart.main --smoke         # the whole pipeline on tiny data
    python -m recipes.quickstart.main finetune.steps=3000 eval.episodes=25 run_dir=runs/qs_long
"""

from __future__ import annotations

import time

from torchrl._utils import timeit

from recipes.common import cli


def run(cfg) -> dict:
    from jopat_rl.training import make_optimizer
    from recipes.common import stages
    from recipes.common.run_dir import make_run_dir
    from recipes.quickstart import utils

    utils.validate(cfg)  # config errors surface here, before any long work
    t_start = time.perf_counter()
    timeit.reset()
    stages.set_threads(cfg)
    run_dir = make_run_dir(cfg)
    logger = stages.make_logger(cfg, "quickstart")

    print(f"[1/5] collecting {cfg.data.num_demos} expert demos of {cfg.data.task} and "
          f"{cfg.data.videos_per_task} action-free videos each of {list(cfg.data.video_tasks)}; [2/5] GT tracks")
    data = utils.make_data(cfg)
    print(f"      {data.info['demo_windows']} demo windows, {data.info['video_windows']} video windows, "
          f"{data.info['frames']} frames")
    print(f"[3/5] pretraining on action-free video ({cfg.pretrain.steps} steps), then finetuning on demos "
          f"({cfg.finetune.steps} steps)")
    train_cfg = stages.make_train_config(cfg, "pretrain")
    model = stages.make_pretrain_model(cfg, data)
    loss = stages.make_loss(cfg, model, data)
    optimizer = make_optimizer(model, train_cfg)
    sampler = stages.make_sampler(cfg, data, "pretrain", train_cfg)
    pre = stages.fit(cfg, "pretrain", model, sampler, train_cfg, run_dir / "pretrain", loss=loss,
                     optimizer=optimizer, logger=logger, progress=cfg.progress)

    train_cfg = stages.make_train_config(cfg, "finetune")
    model = stages.make_finetune_model(cfg, data, init_from=pre.checkpoint)
    loss = stages.make_loss(cfg, model, data)
    optimizer = make_optimizer(model, train_cfg)
    sampler = stages.make_sampler(cfg, data, "finetune", train_cfg)
    ft = stages.fit(cfg, "finetune", model, sampler, train_cfg, run_dir / "finetune", loss=loss,
                    optimizer=optimizer, logger=logger, progress=cfg.progress)

    model = ft.sampling_model
    print(f"[4/5] evaluating on held-out seeds {list(cfg.eval.seeds)} ({cfg.eval.episodes} episodes each)")
    results = {"JOPAT (tiny, EMA)": stages.evaluate_model(cfg, model, progress=cfg.progress)}
    expert, rnd = stages.baselines(cfg)
    results.update({"scripted expert": expert, "random": rnd})
    print("[5/5] writing the report")
    metrics = stages.write_report(cfg, run_dir, model, results, {"pretrain": pre.history, "finetune": ft.history},
                                  extra={"data": data.info}, video=bool(cfg.eval.video))
    return utils.finish(cfg, run_dir, metrics, results, logger, time.perf_counter() - t_start)


if __name__ == "__main__":
    cli.main(run, __file__)

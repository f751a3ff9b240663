"""Finetune JOPAT on demonstrations (all branches), from a pretrained checkpoint or from scratch.

    python -m recipes.finetune.main init_from=runs/pretrain/model_ema.pt   # or init_from=runs/pretrain/model_ema
    python -m recipes.finetune.main --smoke
"""

from __future__ import annotations

from recipes.common import cli


def run(cfg) -> dict:
    from jopat_rl.training import make_optimizer
    from recipes.common import stages
    from recipes.common.run_dir import make_run_dir
    from recipes.finetune import utils

    utils.validate(cfg)  # every config error, before any work
    with stages.distributed(cfg) as dist_info:
        run_dir = make_run_dir(cfg)
        logger = stages.make_logger(cfg, "finetune", dist_info)
        # data: demonstrations (and action-free video to mix in) in replay buffers
        data = utils.make_data(cfg)
        # model (from init_from), loss, optimiser
        train_cfg = stages.make_train_config(cfg, "finetune")
        model = stages.make_finetune_model(cfg, data, cfg.init_from, dist_info)
        loss = stages.make_loss(cfg, model, data)
        optimizer = make_optimizer(model, train_cfg)
        # training loop
        sampler = stages.make_sampler(cfg, data, "finetune", train_cfg, dist_info)
        res = stages.fit(cfg, "finetune", model, sampler, train_cfg, run_dir, loss=loss, optimizer=optimizer,
                         logger=logger, dist_info=dist_info, progress=cfg.progress and dist_info.is_main)
        out = {"checkpoint": str(res.checkpoint), "init_from": cfg.init_from, "steps": len(res.history),
               "final_loss": res.history[-1]["loss"]}
        if not dist_info.is_main:
            return out
        out.update(stages.save_ema(res, run_dir))
        # evaluation and report
        skipped = utils.eval_skipped(cfg, data)
        if skipped is None:
            return utils.evaluate_and_report(cfg, res, data, run_dir, out)
        return utils.report_training(res, data, run_dir, out, skipped)


if __name__ == "__main__":
    cli.main(run, __file__)

"""Pretrain JOPAT on action-free video (action branch masked): ``run_dir/model_ema/`` (safetensors + JSON,
``save_pretrained``), ``run_dir/model_ema.pt`` (the same weights, ``save``) + checkpoints.

    python -m recipes.pretrain.main [key=value ...]
    python -m recipes.pretrain.main --smoke
    torchrun --nproc_per_node=2 -m recipes.pretrain.main --smoke ddp.backend=gloo   # DDP on 2 CPU processes
"""

from __future__ import annotations

from torchrl._utils import timeit

from recipes.common import cli


def run(cfg) -> dict:
    from jopat_rl.training import make_optimizer
    from recipes.common import stages
    from recipes.common.report import plot_loss_curves, write_json
    from recipes.common.run_dir import make_run_dir
    from recipes.pretrain import utils

    utils.validate(cfg)  # every config error, before any work
    with stages.distributed(cfg) as dist_info:
        run_dir = make_run_dir(cfg)
        logger = stages.make_logger(cfg, "pretrain", dist_info)
        # data: action-free videos in a replay buffer
        data = utils.make_data(cfg)
        # model, loss, optimiser
        train_cfg = stages.make_train_config(cfg, "pretrain")
        model = stages.make_pretrain_model(cfg, data, dist_info)
        loss = stages.make_loss(cfg, model, data)
        optimizer = make_optimizer(model, train_cfg)
        # training loop
        sampler = stages.make_sampler(cfg, data, "pretrain", train_cfg, dist_info)
        res = stages.fit(cfg, "pretrain", model, sampler, train_cfg, run_dir, loss=loss, optimizer=optimizer,
                         logger=logger, dist_info=dist_info, progress=cfg.progress and dist_info.is_main)
        out = {"checkpoint": str(res.checkpoint), "steps": len(res.history),
               "final_loss": res.history[-1]["loss"], "world_size": dist_info.world_size, "seconds": res.seconds}
        if not dist_info.is_main:
            return out
        # the EMA weights and the report (no evaluation: the model has no actions to play yet)
        out.update(stages.save_ema(res, run_dir))
        plot_loss_curves({"pretrain": res.history}, run_dir / "loss_curves.png", title="JOPAT video pretraining")
        write_json(run_dir / "metrics.json", {**out, "data": data.info, "timings_s": timeit.todict(percall=False)})
        print(f"pretrained {out['steps']} steps on {dist_info.world_size} process(es): final loss "
              f"{out['final_loss']:.4f}; EMA weights in {out['model_ema']}")
        return out


if __name__ == "__main__":
    cli.main(run, __file__)

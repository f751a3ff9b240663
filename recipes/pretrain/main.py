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
    from recipes.common import stages
    from recipes.pretrain import utils

    with stages.training_run(cfg, utils) as (dist_info, run_dir, logger, data):
        res = stages.pretrain(cfg, data, run_dir, logger=logger, dist_info=dist_info,
                              progress=cfg.progress and dist_info.is_main)
        out = {"checkpoint": str(res.checkpoint), "steps": len(res.history),
               "final_loss": res.history[-1]["loss"], "world_size": dist_info.world_size, "seconds": res.seconds}
        if dist_info.is_main:
            res.sampling_model.save(run_dir / "model_ema.pt")
            res.sampling_model.save_pretrained(run_dir / "model_ema")  # the format to share: nothing pickled
            out["model_ema"] = str(run_dir / "model_ema.pt")
            out["model_ema_dir"] = str(run_dir / "model_ema")
            from recipes.common.report import plot_loss_curves, write_json

            plot_loss_curves({"pretrain": res.history}, run_dir / "loss_curves.png", title="JOPAT video pretraining")
            write_json(run_dir / "metrics.json", {**out, "data": data.info,
                                                  "timings_s": timeit.todict(percall=False)})
            print(f"pretrained {out['steps']} steps on {dist_info.world_size} process(es): final loss "
                  f"{out['final_loss']:.4f}; EMA weights in {out['model_ema']}")
        return out


if __name__ == "__main__":
    cli.main(run, __file__)

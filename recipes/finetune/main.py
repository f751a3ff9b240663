"""Finetune JOPAT on demonstrations (all branches), from a pretrained checkpoint or from scratch.

    python -m recipes.finetune.main init_from=runs/pretrain/model_ema.pt   # or init_from=runs/pretrain/model_ema
    python -m recipes.finetune.main --smoke
"""

from __future__ import annotations

from recipes.common import cli


def run(cfg) -> dict:
    from recipes.common import stages
    from recipes.finetune import utils

    with stages.training_run(cfg, utils) as (dist_info, run_dir, logger, data):
        res = stages.finetune(cfg, data, run_dir, init_from=cfg.init_from, logger=logger, dist_info=dist_info,
                              progress=cfg.progress and dist_info.is_main)
        out = {"checkpoint": str(res.checkpoint), "init_from": cfg.init_from, "steps": len(res.history),
               "final_loss": res.history[-1]["loss"]}
        if not dist_info.is_main:
            return out
        model = res.sampling_model
        model.save(run_dir / "model_ema.pt")
        model.save_pretrained(run_dir / "model_ema")  # the format to share: safetensors + JSON, nothing pickled
        out["model_ema"] = str(run_dir / "model_ema.pt")
        out["model_ema_dir"] = str(run_dir / "model_ema")
        results = {}
        if cfg.eval.episodes and data.info.get("kind", "metaworld") == "metaworld":
            results["JOPAT (tiny, EMA)"] = stages.evaluate_model(cfg, model)
            expert, rnd = stages.baselines(cfg)
            results.update({"scripted expert": expert, "random": rnd})
            metrics = stages.write_report(cfg, run_dir, model, results, {"finetune": res.history},
                                          extra={"data": data.info, **out}, video=bool(cfg.eval.video))
            print("\n".join(["", f"finetuned {out['steps']} steps from {cfg.init_from or 'scratch'}:",
                             *stages.summary_lines(results), "  " + stages.track_summary(metrics["track_metrics"])]))
            out["results"], out["track_metrics"] = metrics["results"], metrics["track_metrics"]
        else:
            from recipes.common.report import plot_loss_curves, write_json

            plot_loss_curves({"finetune": res.history}, run_dir / "loss_curves.png")
            write_json(run_dir / "metrics.json", {**out, "data": data.info})
            print(f"finetuned {out['steps']} steps; EMA weights in {out['model_ema']}")
        return out


if __name__ == "__main__":
    cli.main(run, __file__)

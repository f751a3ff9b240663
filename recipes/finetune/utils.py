"""The config check, the data and the report of the finetuning recipe."""

from __future__ import annotations

from recipes.common import checks, stages
from recipes.common.recipe_config import Checker


def validate(cfg) -> None:
    c = Checker(cfg, "recipes/finetune/config.yaml")
    checks.check_common(c)
    checks.check_model(c)
    checks.check_data(c, need_demos=True, need_video=False)
    checks.check_stage(c, "finetune")
    frac = c.number("finetune.demo_fraction", 0.0, 1.0, strict_min=True)
    if frac is not None and frac < 1.0 and not c.get("data.video_tasks", []):
        c.add("finetune.demo_fraction < 1 mixes in action-free video: set data.video_tasks and data.videos_per_task")
    if c.get("init_from", None) is not None:
        c.path("init_from", "file_or_dir",
               " (a checkpoint from recipes/pretrain: run_dir/model_ema/, run_dir/model_ema.pt or checkpoints/ckpt_*.pt)")
    from jopat_rl.training.checkpoint import REINIT_GROUPS

    reinit = c.get("init_from_reinit", None) or []
    if isinstance(reinit, str) or not all(g in REINIT_GROUPS for g in reinit):
        c.add(f"init_from_reinit: expected a list of {sorted(REINIT_GROUPS)} (e.g. init_from_reinit=[action]), "
              f"got {reinit!r}")
    if c.get("eval.episodes", 0):
        checks.check_eval(c)
    c.raise_if_any()


def make_data(cfg):
    """Demonstration buffers (and action-free video ones when ``data.video_tasks``), for ``finetune.batch_size``."""
    bs = cfg.finetune.batch_size
    return stages.make_data(cfg, demos=True, videos=bool(cfg.data.video_tasks), batch_size=bs, progress=cfg.progress)


def evaluate_and_report(cfg, res, data, run_dir, out: dict) -> dict:
    """The EMA model on the held-out seeds next to the scripted expert and a random policy, the sampled
    tracks, and the run directory's report (:func:`recipes.common.stages.write_report`)."""
    model = res.sampling_model
    results = {"JOPAT (tiny, EMA)": stages.evaluate_model(cfg, model)}
    expert, rnd = stages.baselines(cfg)
    results.update({"scripted expert": expert, "random": rnd})
    metrics = stages.write_report(cfg, run_dir, model, results, {"finetune": res.history},
                                  extra={"data": data.info, **out}, video=bool(cfg.eval.video))
    print("\n".join(["", f"finetuned {out['steps']} steps from {cfg.init_from or 'scratch'}:",
                     *stages.summary_lines(results), "  " + stages.track_summary(metrics["track_metrics"])]))
    out["results"], out["track_metrics"] = metrics["results"], metrics["track_metrics"]
    return out


def eval_skipped(cfg, data) -> str | None:
    """Why the run is not evaluated (``None``: it is): ``eval.episodes=0``, or data other than Meta-World's,
    whose env this recipe does not build."""
    kind = data.info.get("kind", "metaworld")
    if not cfg.eval.episodes:
        return "eval.episodes=0"
    if kind != "metaworld":
        return (f"data.kind={kind}: this recipe evaluates in Meta-World only; evaluate the model directory "
                f"in its own env (docs/lerobot.md: lerobot-eval)")
    return None


def training_lines(out: dict, skipped: str) -> list[str]:
    """The last lines of a run without evaluation: why, and where the model directory is."""
    return [f"evaluation skipped: {skipped}",
            f"finetuned {out['steps']} steps; model directory (from_pretrained): {out['model_ema_dir']}"]


def report_training(res, data, run_dir, out: dict, skipped: str) -> dict:
    """Loss curves and metrics.json of a run without evaluation (:func:`eval_skipped` says why)."""
    from recipes.common.report import plot_loss_curves, write_json

    plot_loss_curves({"finetune": res.history}, run_dir / "loss_curves.png")
    write_json(run_dir / "metrics.json", {**out, "data": data.info, "eval_skipped": skipped})
    print("\n".join(training_lines(out, skipped)))
    return out

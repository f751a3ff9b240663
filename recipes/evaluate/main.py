"""Evaluate a JOPAT checkpoint on Meta-World, LIBERO (50 init states per task) or SO-101 sim.

    python -m recipes.evaluate.main checkpoint=runs/quickstart/finetune/model_ema.pt eval.num_workers=2
    python -m recipes.evaluate.main --config-name=libero checkpoint=... eval.num_workers=15

The episodes run through the evaluator's worker processes (:func:`jopat_rl.evaluation.evaluate` with specs):
``eval.num_workers`` simulator processes, one batched policy call per step, every finished episode appended
to ``run_dir/episodes.jsonl`` (a rerun of the same command resumes; a crashed simulator is a recorded
fault). ``eval.video=true`` takes the in-process collector path (:func:`jopat_rl.evaluation.evaluate` without
specs), which
can attach a video recorder to its envs.
"""

from __future__ import annotations

from recipes.common import cli


def run(cfg) -> dict:
    from omegaconf import OmegaConf

    from jopat_rl.atomic import atomic_write_text
    from jopat_rl.evaluation import episode_specs
    from recipes.common import builders, stages
    from recipes.common.report import success_table, write_json
    from recipes.common.run_dir import make_run_dir
    from recipes.evaluate import utils

    utils.validate(cfg)
    stages.set_threads(cfg)
    model = utils.make_model(cfg)  # first: a missing pretrained weight stops the run before any work
    run_dir = make_run_dir(cfg)
    factory = utils.make_env_factory(cfg, model)
    task_list = utils.tasks(cfg)
    policy = builders.make_policy(model, seed=cfg.seed)
    report = utils.evaluate_policy(cfg, policy, factory, task_list, model, run_dir)
    rows = {f"JOPAT {t}": r for t, r in report.results.items()}
    if cfg.env.kind == "metaworld" and cfg.eval.baselines:
        # the expert plays the first eval.baseline_episodes of JOPAT's own episodes (same layouts, paired)
        n = min(int(cfg.eval.baseline_episodes), int(cfg.eval.episodes))
        paired = None if cfg.eval.video else episode_specs(task_list, list(cfg.eval.seeds), n, int(cfg.env.max_steps))
        for t in task_list:
            e, r = builders.evaluate_baselines(t, list(cfg.eval.seeds), n, cfg.env.max_steps, specs=paired,
                                               num_workers=int(cfg.eval.num_workers))
            rows[f"scripted expert {t}"], rows[f"random {t}"] = e, r
    text = "## Per task\n\n" + report.table() + "\n\n## With baselines\n\n" + success_table(rows) + "\n"
    if cfg.env.kind == "libero":
        suites = {col: [t for t in task_list if t.startswith(s + ":")] for col, s in cfg.env.suites.items()}
        text += "\n## Paper Table 1 layout\n\n" + report.suite_table(suites, method="JOPAT") + "\n"
    atomic_write_text(run_dir / "success_table.md", text)
    out = {"checkpoint": cfg.checkpoint, "results": {k: v.as_dict() for k, v in rows.items()},
           "config": OmegaConf.to_container(cfg, resolve=True)}
    write_json(run_dir / "metrics.json", out)
    print(text)
    return out


if __name__ == "__main__":
    cli.main(run, __file__)

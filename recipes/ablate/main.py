"""Train and evaluate the JOPAT variants (and/or pretrained vs scratch) under one budget; write the table.

    python -m recipes.ablate.main
    python -m recipes.ablate.main variants=[joint] arms=[scratch,pretrained] data.num_demos=10
"""

from __future__ import annotations

import time

from torchrl._utils import timeit

from recipes.common import cli


def run(cfg) -> dict:
    from omegaconf import OmegaConf

    from jopat_rl.data.windows import WindowSpec
    from jopat_rl.loggers import make_logger
    from recipes.ablate import utils
    from recipes.common import stages
    from recipes.common.report import ablation_table, plot_loss_curves, success_table, track_table, write_json

    utils.validate(cfg)
    t0 = time.perf_counter()
    timeit.reset()
    stages.set_threads(cfg)
    run_dir = utils.make_run_dir(cfg)
    logger = make_logger(cfg.logger, run_dir, "ablate")
    data = utils.make_data(cfg)
    task = cfg.data.task
    results, rows, histories, notes, tracks = {}, {}, {}, {}, {}
    windows = {}  # held-out windows with GT tracks, per window shape (built once, shared by the variants)
    for variant in cfg.variants:
        mcfg = stages.cfg_model(cfg, variant=variant)
        for arm in cfg.arms:
            name = variant if list(cfg.arms) == ["pretrained"] else f"{variant} ({arm})"
            vdir = run_dir / f"{variant}_{arm}"
            init = None
            if arm == "pretrained" and variant != "action_only":
                pre = stages.pretrain(cfg, data, vdir / "pretrain", logger=logger, model_cfg=mcfg,
                                      progress=cfg.progress)
                init, histories[f"{name} pretrain"] = pre.checkpoint, pre.history
            elif arm == "pretrained":
                notes[name] = "no future-state branch: not pretrainable on video; finetuning budget only"
            ft = stages.finetune(cfg, data, vdir / "finetune", init_from=init, logger=logger, model_cfg=mcfg,
                                 progress=cfg.progress)
            histories[f"{name} finetune"] = ft.history
            r = stages.evaluate_model(cfg, ft.sampling_model)
            results[name] = {task: r}
            rows[name] = r
            if mcfg.has_track:
                key = (mcfg.image_size, mcfg.track_grid, WindowSpec.from_config(mcfg))
                if key not in windows:
                    windows[key] = stages.held_out_windows(cfg, mcfg)
                tracks[name] = stages.track_metrics(cfg, ft.sampling_model, windows[key])
            else:
                tracks[name] = None
            print(f"[ablate] {name}: {r.successes}/{r.episodes} successes; {stages.track_summary(tracks[name])}",
                  flush=True)
            write_json(run_dir / "partial.json", {k: v.as_dict() for k, v in rows.items()})
    expert, rnd = stages.baselines(cfg)
    rows.update({"scripted expert": expert, "random": rnd})
    table = ablation_table(results, [task])
    table += "\n\nFinal finetuning losses (mean of the last 50 steps):\n\n| Variant | loss | loss_action |\n|---|---:|---:|\n"
    for k, h in histories.items():
        if k.endswith("finetune") and h:
            tail = h[-50:]
            table += (f"| {k[:-len(' finetune')]} | {sum(r['loss'] for r in tail) / len(tail):.4f} | "
                      f"{sum(r['loss_action'] for r in tail) / len(tail):.4f} |\n")
    full = success_table(rows)
    budget = (f"data: {cfg.data.num_demos} demos of {task} + {cfg.data.videos_per_task} action-free videos each of "
              f"{list(cfg.data.video_tasks)}; pretrain {cfg.pretrain.steps} x {cfg.pretrain.batch_size}, "
              f"finetune {cfg.finetune.steps} x {cfg.finetune.batch_size}; held-out seeds {list(cfg.eval.seeds)} x "
              f"{cfg.eval.episodes} episodes, {cfg.eval.max_steps} steps max")
    text = f"# JOPAT ablation (tiny)\n\n{budget}\n\n## Table 3 layout (SR %)\n\n{table}\n\n## With 95% Wilson intervals\n\n{full}\n"
    if any(m is not None for m in tracks.values()):
        m0 = next(m for m in tracks.values() if m is not None)
        text += (f"\n## Sampled tracks (held-out seeds {m0['seeds']}, anchors t = 0, {m0['every']}, ..., "
                 f"{m0['windows']} windows)\n\nError on GT-visible points; TAP-Vid δ_avg / OA / AJ with thresholds "
                 f"{m0['thresholds_px']} px at {m0['image_size']}x{m0['image_size']} (1-16 px at 256x256); "
                 f"'-': no visibility head.\n\n{track_table(tracks)}\n")
    if notes:
        text += "\nNotes:\n" + "\n".join(f"- {k}: {v}" for k, v in notes.items()) + "\n"
    (run_dir / "ablation_table.md").write_text(text)
    plot_loss_curves({k: v for k, v in histories.items() if k.endswith("finetune")}, run_dir / "loss_curves.png",
                     title="finetuning loss per variant")
    out = {"results": {k: v.as_dict() for k, v in rows.items()}, "track_metrics": tracks, "notes": notes,
           "budget": budget, "wall_time_s": round(time.perf_counter() - t0, 1), "timings_s": timeit.todict(percall=False),
           "config": OmegaConf.to_container(cfg, resolve=True)}
    write_json(run_dir / "metrics.json", out)
    print("\n" + text)
    return out


if __name__ == "__main__":
    cli.main(run, __file__)

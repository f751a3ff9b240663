"""The multi-task Meta-World benchmark: every arm x training seed, trained and evaluated under one budget.

    python -m recipes.ablate.main                          # all arms, 3 training seeds (a long run)
    python -m recipes.ablate.main seeds=[0] eval.episodes=10
    python -m recipes.ablate.main --smoke                  # the pipeline on tiny data
    python -m recipes.ablate.main report_only=true         # the report of what is on disk, nothing run

Each (arm, training seed) trains one task-conditioned model on the demonstrations of every task
(``joint_pretrained`` first pretrains on the action-free videos) and plays the same
``eval.episodes`` held-out episodes of every task (:func:`~jopat_rl.evaluation.first_episodes`), so
arms pair episode by episode. The report (``table.md``, ``metrics.json``, ``benchmark.png``) gives
each arm's success with a 95% interval bootstrapped over training seeds and episodes, and the paired
difference of ``reference_arm`` against every other arm with its interval and the smallest
difference the run could have detected. Rerunning the command resumes; several processes running
it share the (arm, seed) jobs.
"""

from __future__ import annotations

import time
from pathlib import Path

from torchrl._utils import timeit

from recipes.common import cli


def train_arm(cfg, data, arm: str, spec, folder: Path):
    """Pretrain (if the arm is pretrained) and finetune; both resume from their checkpoints."""
    from recipes.common import stages

    model_cfg = stages.model_config(cfg, data, variant=spec.variant)
    init = None
    if spec.pretrained:
        init = stages.pretrain(cfg, data, folder / "pretrain", model_cfg=model_cfg, progress=cfg.progress).checkpoint
    return stages.finetune(cfg, data, folder / "finetune", init_from=init, model_cfg=model_cfg,
                           progress=cfg.progress).sampling_model


def evaluate_cell(cfg, policy_fn, env_factory, task: str, path: Path, meta: dict) -> list[dict]:
    """Play the missing episodes of one (policy, task) in chunks of ``eval.num_envs``, saving after each."""
    from jopat_rl.evaluation import first_episodes
    from recipes.ablate import utils

    done = utils.read_episodes(path)
    todo = utils.episode_layouts(cfg)[len(done):]
    step = int(cfg.eval.num_envs)
    for i in range(0, len(todo), step):
        chunk = todo[i:i + step]
        eps = first_episodes(policy_fn(len(chunk)), env_factory, task, chunk, int(cfg.eval.max_steps), key="layout")
        done += [e.as_dict() for e in eps]
        utils.write_episodes(path, done, meta)
    return done


def track_metrics(cfg, model, seed: int) -> dict:
    """Sampled-track metrics per task on held-out windows (every ``eval.track_every``-th anchor of an
    expert episode of ``MT1(task, seed=eval.layout_seed)``), with the task's index for the task-conditioned
    model."""
    from jopat_rl.data.windows import WindowSpec
    from jopat_rl.devices import make_generator, module_device
    from jopat_rl.evaluation import sampled_track_metrics
    from jopat_rl.modules import task_index_of
    from recipes.ablate import utils
    from recipes.common import builders

    out = {}
    for task in utils.tasks(cfg):
        w = builders.held_out_windows(task, cfg.data.camera, model.cfg.image_size, model.cfg.track_grid[0],
                                      int(cfg.data.steps), [int(cfg.eval.layout_seed)], cfg.work_dir,
                                      spec=WindowSpec.from_config(model.cfg), every=int(cfg.eval.get("track_every", 4)))
        if model.cfg.task_conditioning != "none":
            w["task_index"] = task_index_of(model.cfg.task_names, [task] * w.batch_size[0])
        out[task] = sampled_track_metrics(model, w, generator=make_generator(module_device(model), seed))
    return out


def run_job(cfg, data, arm: str, seed: int, run_dir: Path) -> bool:
    """Train and evaluate one (arm, seed) unless another live process holds it; True if it ran."""
    from recipes.ablate import utils
    from recipes.ablate.report import provenance

    folder = utils.job_dir(run_dir, arm, seed)
    with utils.claim(folder) as mine:
        if not mine:
            print(f"[ablate] {arm} seed {seed}: held by another process, skipped", flush=True)
            return False
        scfg = utils.seed_config(cfg, seed)
        t0 = time.perf_counter()
        with utils.wall_time_record(folder, provenance()):
            _train_and_evaluate(cfg, scfg, data, arm, seed, folder)
        print(f"[ablate] {arm} seed {seed}: done in {(time.perf_counter() - t0) / 60:.1f} min", flush=True)
        return True


def _train_and_evaluate(cfg, scfg, data, arm: str, seed: int, folder: Path) -> None:
    """Train (resuming) the job's model, then its missing track metrics and episodes."""
    from recipes.ablate import utils
    from recipes.ablate.report import provenance
    from recipes.common import builders
    from recipes.common.report import write_json

    with timeit(f"train/{arm}"):
        model = train_arm(scfg, data, arm, cfg.arms[arm], folder)
    if model.cfg.has_track and not (folder / "track_metrics.json").exists():
        with timeit(f"track_metrics/{arm}"):
            write_json(folder / "track_metrics.json", track_metrics(cfg, model, seed))
    factory = builders.make_eval_env_factory(model.cfg, cfg.data.camera, int(cfg.eval.max_steps),
                                             layout_seed=int(cfg.eval.layout_seed))
    meta = {"arm": arm, "seed": seed, "variant": cfg.arms[arm].variant,
            "pretrained": bool(cfg.arms[arm].pretrained), **provenance()}
    for task in utils.tasks(cfg):
        with timeit(f"evaluate/{arm}"):
            eps = evaluate_cell(cfg, lambda n: builders.make_policy(model, seed=seed), factory, task,
                                folder / "episodes" / f"{task}.json", {**meta, "task": task})
        print(f"[ablate] {arm} seed {seed} {task}: {sum(e['success'] for e in eps)}/{len(eps)}", flush=True)


def run_baselines(cfg, run_dir: Path) -> None:
    """The scripted expert and a uniform-random policy on the same episodes (state-only env)."""
    from functools import partial

    from torchrl.data import Bounded
    from torchrl.envs.utils import RandomPolicy

    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.experts import make_metaworld_expert
    from recipes.ablate import utils
    from recipes.ablate.report import provenance

    factory = partial(make_metaworld_env, seed=int(cfg.eval.layout_seed), pixels=False,
                      max_steps=int(cfg.eval.max_steps))
    for name in ("expert", "random"):
        for task in utils.tasks(cfg):
            def policy_fn(n, task=task, name=name):
                if name == "expert":
                    return make_metaworld_expert(task)
                return RandomPolicy(Bounded(-1.0, 1.0, shape=(n, 4)))

            evaluate_cell(cfg, policy_fn, factory, task, run_dir / "baselines" / name / f"{task}.json",
                          {"arm": name, "task": task, **provenance()})


def run(cfg) -> dict:
    from recipes.ablate import report, utils
    from recipes.common import stages
    from recipes.common.run_dir import make_run_dir

    cfg = utils.prepare(cfg)  # fills model.task_names, which the model check needs
    utils.validate(cfg)
    timeit.reset()
    stages.set_threads(cfg)
    run_dir = make_run_dir(cfg)
    t0 = time.perf_counter()
    print(f"[ablate] {len(cfg.arms)} arms x {len(cfg.seeds)} training seeds on {len(utils.tasks(cfg))} tasks, "
          f"{cfg.eval.episodes} episodes per task; results under {run_dir}/", flush=True)
    if not cfg.get("report_only", False):
        data = utils.make_data(cfg)
        for seed in cfg.seeds:  # seed-major: a stopped run has complete seeds for every arm
            for arm in utils.selected_arms(cfg):
                run_job(cfg, data, arm, int(seed), run_dir)
        if cfg.eval.get("baselines", True):
            run_baselines(cfg, run_dir)
    out = report.write_report(cfg, run_dir)
    out["wall_time_s"] = round(time.perf_counter() - t0, 1)
    print("\n" + out["text"])
    return out


if __name__ == "__main__":
    cli.main(run, __file__)

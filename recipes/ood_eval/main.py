"""OOD evaluation: a policy under each perturbation, written as the paper's Table 7 (rows = tasks).

    python -m recipes.ood_eval.main run_dir=runs/ood_eval
    python -m recipes.ood_eval.main +policies.jopat=runs/train/model.pt episodes=10 select=[clean,occluder]

Every (policy, variant, task, seed) runs through :func:`jopat_rl.evaluation.evaluate` on
``make_metaworld_env(..., perturbations=parse_perturbations(spec))`` (or, with ``env: libero``,
:func:`jopat_rl.envs.perturbations.libero.make_libero_ood_env`). Simulator faults end their
episode as a failure and are counted (``FaultGuard``). Outputs under ``run_dir``: ``table.md``
(one Table-7-style table per policy with the variants as columns, and, with several policies,
one per variant with the policies as columns), ``results.json`` (every episode) and the
resolved ``config.yaml``.

Policies: ``expert`` (Meta-World scripted expert, reads the state), ``random``, or a checkpoint
path (a ``JOPATWorldModel.save`` file or a training checkpoint, whose EMA weights are used, +
``make_jopat_policy``; the env then renders at the checkpoint's ``cfg.image_size`` with a
``cfg.obs_history`` frame history). The env keeps ``MetaWorldEnv``'s camera convention (upright
``corner*`` frames), the one the jopat-rl Meta-World recipes train on
(:class:`~jopat_rl.data.sources.MetaWorldExpertSource`).
"""
from __future__ import annotations

import json
import os
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from recipes.common import cli  # noqa: E402


def load_policy(spec: str, tasks: list[str], device: str = "auto"):
    """``(policy, env_kwargs)`` for ``"expert"``, ``"random"`` or a checkpoint path (its model on ``device``)."""
    if spec == "random":
        return "random", {}
    if spec == "expert":
        from jopat_rl.experts import make_metaworld_expert

        return {t: make_metaworld_expert(t) for t in tasks}, {}
    if not Path(spec).is_file():
        raise FileNotFoundError(f"policy {spec!r}: not 'expert', 'random' or an existing checkpoint file")
    from jopat_rl.devices import resolve_device
    from jopat_rl.modules import make_jopat_policy
    from jopat_rl.training.checkpoint import load_world_model

    model = load_world_model(spec, use_ema=True)  # a training checkpoint (EMA weights) or a model file
    return make_jopat_policy(model.to(resolve_device(device))), {"image_size": model.cfg.image_size,
                                                                "frame_history": model.cfg.obs_history}


def table7(rows: dict[str, dict[str, float]], columns: list[str], title: str = "Task") -> str:
    """Markdown in the layout of the paper's Table 7: one row per task, one SR column per
    variant/checkpoint, then an ``Avg.`` row (unweighted mean over tasks); SR as fractions."""
    from jopat_rl.evaluation.tables import markdown_table

    avg = {c: sum(r[c] for r in rows.values() if c in r) / max(1, sum(c in r for r in rows.values()))
           for c in columns}
    body = [[task, *(f"{cells[c]:.2f}" if c in cells else "-" for c in columns)] for task, cells in rows.items()]
    return markdown_table([title, *columns], [*body, ["Avg.", *(f"{avg[c]:.2f}" for c in columns)]])


def plan(cfg) -> dict:
    """The run as a plain dict: the config with ``variants`` narrowed to ``select`` (LIBERO: its
    ``libero.variants``); ``run_dir`` and ``select`` are not part of it. This is the ``config.yaml`` written."""
    from omegaconf import OmegaConf

    d = OmegaConf.to_container(cfg, resolve=True)
    d.pop("run_dir", None)
    select = list(d.pop("select", None) or [])
    unknown = [v for v in select if v not in d["variants"]]
    if unknown:
        from recipes.common.recipe_config import RecipeConfigError

        raise RecipeConfigError(f"select: {unknown} are not variants; the variants are {list(d['variants'])} "
                                f"(add one with ++variants.NAME=SPEC)")
    if select:
        d["variants"] = {v: d["variants"][v] for v in select}
    if d.get("env", "metaworld") == "libero":
        d["variants"] = {v: v for v in d.get("libero", {}).get("variants", ["clean"])}
    return d


def _factory(cfg: dict, vname: str, vspec: str, env_kwargs: dict):
    """``factory(task, seed)`` of the variant's perturbed env."""
    if cfg.get("env", "metaworld") == "libero":
        from jopat_rl.envs.perturbations.libero import make_libero_ood_env

        suite = cfg.get("libero", {}).get("suite", "libero_10")

        def factory(task, seed, _v=vname, _suite=suite):
            return make_libero_ood_env(_v, int(task), base_suite=_suite, seed=seed,
                                       image_size=cfg.get("image_size", 224))
        return factory
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.envs.perturbations import parse_perturbations

    kw = dict(camera=cfg.get("camera", "corner"), max_steps=cfg.get("max_steps"),
              image_size=cfg.get("image_size", 64), pixels=bool(cfg.get("render", True) or env_kwargs))
    kw.update(env_kwargs)
    return partial(make_metaworld_env, perturbations=parse_perturbations(vspec), **kw)


def evaluate_all(cfg: dict) -> dict:
    """``{policy: {variant: {task: TaskResult.as_dict()}}}`` for the plan ``cfg`` (:func:`plan`)."""
    from jopat_rl.evaluation import evaluate

    tasks, variants, policies = cfg["tasks"], cfg["variants"], cfg["policies"]
    results: dict = {}
    for pname, pspec in policies.items():
        policy, env_kwargs = load_policy(str(pspec), tasks, cfg.get("device", "auto")) \
            if cfg.get("env", "metaworld") == "metaworld" else (str(pspec), {})
        for vname, vspec in variants.items():
            t0 = time.perf_counter()
            report = evaluate(policy, _factory(cfg, vname, vspec, env_kwargs), episodes=int(cfg["episodes"]),
                              seeds=cfg.get("seeds", [0]), tasks=[str(t) for t in tasks])
            for r in report:
                results.setdefault(pname, {}).setdefault(vname, {})[r.task] = r.as_dict()
            faults = sum(r.num_faults for r in report)
            print(f"[ood_eval] {pname:>8s} | {vname:<18s} | "
                  + "  ".join(f"{r.task}={r.success_rate:.2f}" for r in report)
                  + (f" | {faults} faults" if faults else "") + f" | {time.perf_counter() - t0:.0f}s", flush=True)
    return results


def tables(results: dict, cfg: dict) -> str:
    tasks, variants = [str(t) for t in cfg["tasks"]], list(cfg["variants"])
    out = []
    for pname, per_variant in results.items():
        rows = {t: {v: per_variant[v][t]["success_rate"] for v in variants if t in per_variant.get(v, {})}
                for t in tasks}
        out.append(f"### Policy `{pname}` ({cfg['policies'][pname]}): SR per perturbation\n\n" + table7(rows, variants))
    if len(results) > 1:
        for v in variants:
            rows = {t: {p: results[p][v][t]["success_rate"] for p in results if t in results[p].get(v, {})}
                    for t in tasks}
            out.append(f"### Variant `{v}` ({cfg['variants'][v]}): SR per policy\n\n" + table7(rows, list(results)))
    n = int(cfg["episodes"]) * len(cfg.get("seeds", [0]))
    faults = sum(len(r.get("faults", [])) for pv in results.values() for vv in pv.values() for r in vv.values())
    out.append(f"{n} episodes per cell (seeds {cfg.get('seeds', [0])}), max_steps={cfg.get('max_steps')}; "
               f"{faults} episodes ended in a simulator fault (counted as failures).")
    return "\n\n".join(out) + "\n"


def run(cfg) -> dict:
    import yaml

    from jopat_rl.devices import resolve_device
    from recipes.common.run_dir import make_run_dir

    resolve_device(cfg.get("device", "auto"))  # an unknown device is refused before any episode
    d = plan(cfg)
    out = make_run_dir(cfg)
    (out / "config.yaml").write_text(yaml.safe_dump(d, sort_keys=False))
    t0 = time.perf_counter()
    results = evaluate_all(d)
    text = tables(results, d) + f"\nWall time: {time.perf_counter() - t0:.0f} s.\n"
    (out / "table.md").write_text(text)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    print(text)
    return results


if __name__ == "__main__":
    cli.main(run, __file__)

"""The benchmark's report, rebuilt from the episode files: Table 3 layout, intervals, paired differences.

Only complete (arm, seed) jobs enter the statistics (every task with all ``eval.episodes``); the
table says how many seeds each arm has, so a partial run reports what it has.
"""

from __future__ import annotations

import functools
import os
import platform
import socket
import subprocess
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf

from jopat_rl.atomic import atomic_write_text
from recipes.ablate import utils
from recipes.common.report import _subplots, write_json


@functools.lru_cache(maxsize=1)
def provenance() -> dict:
    """Commit, machine and command of this process, stored beside every result (read once, at the
    first call: the checkout may move on while a long run goes)."""
    try:
        commit = subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True,
                                         stderr=subprocess.DEVNULL).strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"commit": commit, "machine": f"{socket.gethostname()}: {cpu}, {os.cpu_count()} cores, "
            f"{torch.get_num_threads()} torch thread(s)", "command": " ".join(sys.argv)}


def load_arm(cfg, run_dir: Path, arm: str) -> tuple[torch.Tensor | None, list[int]]:
    """``success [seeds, tasks, episodes]`` of the arm's complete seeds, and those seeds."""
    n, rows, seeds = int(cfg.eval.episodes), [], []
    for seed in cfg.seeds:
        cells = [utils.read_episodes(utils.job_dir(run_dir, arm, int(seed)) / "episodes" / f"{t}.json")
                 for t in utils.tasks(cfg)]
        if all(len(c) >= n for c in cells):
            rows.append([[bool(e["success"]) for e in c[:n]] for c in cells])
            seeds.append(int(seed))
    return (torch.tensor(rows) if rows else None), seeds


def load_baseline(cfg, run_dir: Path, name: str) -> torch.Tensor | None:
    n = int(cfg.eval.episodes)
    cells = [utils.read_episodes(run_dir / "baselines" / name / f"{t}.json") for t in utils.tasks(cfg)]
    if not all(len(c) >= n for c in cells):
        return None
    return torch.tensor([[[bool(e["success"]) for e in c[:n]] for c in cells]])


def _mean_leaves(items: list):
    """Element-wise mean of nested dicts / lists of numbers (``None`` where any item has ``None``)."""
    first = items[0]
    if isinstance(first, dict):
        return {k: _mean_leaves([it[k] for it in items]) for k in first}
    if isinstance(first, list):
        return [_mean_leaves([it[i] for it in items]) for i in range(len(first))]
    if any(v is None or isinstance(v, (str, bool)) for v in items):
        return first if all(v == first for v in items) else None
    return sum(items) / len(items)


def load_track_metrics(cfg, run_dir: Path, arm: str) -> dict | None:
    """The arm's sampled-track metrics averaged over training seeds and tasks (None: no tracks or none yet)."""
    import json

    found = []
    for seed in cfg.seeds:
        p = utils.job_dir(run_dir, arm, int(seed)) / "track_metrics.json"
        if p.exists():
            found += list(json.loads(p.read_text()).values())
    if not found:
        return None
    m = _mean_leaves(found)
    m["windows"] = sum(f["windows"] for f in found)
    return m


def episode_counts(cfg, run_dir: Path) -> dict:
    """``{arm: {task: (successes, episodes)}}`` over every seed, finished or not (the run's progress)."""
    out = {}
    for arm in cfg.arms:
        row = {}
        for task in utils.tasks(cfg):
            eps = [e for seed in cfg.seeds
                   for e in utils.read_episodes(utils.job_dir(run_dir, arm, int(seed)) / "episodes" / f"{task}.json")]
            row[task] = (sum(bool(e["success"]) for e in eps), len(eps))
        out[arm] = row
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _seeds(arm: dict, seeds: list[int]) -> torch.Tensor:
    """The arm's ``success`` rows of the given training seeds, in that order."""
    return arm["success"][[arm["seeds"].index(s) for s in seeds]]


def summarise(cfg, run_dir: Path) -> dict:
    from jopat_rl.evaluation import bootstrap_mean, paired_difference

    boot = dict(resamples=int(cfg.bootstrap.resamples), seed=int(cfg.bootstrap.seed))
    arms = {}
    for arm in cfg.arms:
        x, seeds = load_arm(cfg, run_dir, arm)
        if x is None:
            continue
        mean, lo, hi = bootstrap_mean(x, **boot)
        arms[arm] = {"success": x, "seeds": seeds, "mean": mean, "ci95": (lo, hi),
                     "per_task": x.float().mean(dim=(0, 2)).tolist(),
                     "per_seed": x.float().mean(dim=(1, 2)).tolist()}
    ref = cfg.get("reference_arm", "joint")
    diffs = {}
    if ref in arms:
        for arm, r in arms.items():
            if arm == ref:
                continue
            common = sorted(set(r["seeds"]) & set(arms[ref]["seeds"]))
            if not common:
                continue
            diffs[arm] = {**paired_difference(_seeds(arms[ref], common), _seeds(r, common), **boot), "seeds": common}
    baselines = {}
    for name in ("expert", "random"):
        x = load_baseline(cfg, run_dir, name)
        if x is not None:
            baselines[name] = {"mean": float(x.float().mean()), "per_task": x.float().mean(dim=(0, 2)).tolist()}
    from jopat_rl import JOPATConfig

    tracks = {}
    for arm, spec in cfg.arms.items():
        m = load_track_metrics(cfg, run_dir, arm)
        if m is not None or not JOPATConfig.tiny(variant=spec.variant).has_track:
            tracks[arm] = m  # None: the variant predicts no tracks
    return {"arms": arms, "differences": diffs, "reference": ref, "baselines": baselines, "tracks": tracks,
            "counts": episode_counts(cfg, run_dir)}


def _success_rows(tasks: list[str], arms: dict, base: dict) -> list[list[str]]:
    """The Table-3 rows: per task, the average, its interval, per training seed, the seed count."""
    blank = [""] * len(base)
    rows = [[t, *(_pct(arms[a]["per_task"][i]) for a in arms), *(_pct(base[b]["per_task"][i]) for b in base)]
            for i, t in enumerate(tasks)]
    rows.append(["**Average SR**", *(f"**{_pct(arms[a]['mean'])}**" for a in arms),
                 *(f"**{_pct(base[b]['mean'])}**" for b in base)])
    rows.append(["95% interval", *(f"[{_pct(arms[a]['ci95'][0])}, {_pct(arms[a]['ci95'][1])}]" for a in arms), *blank])
    rows.append(["per training seed", *(" / ".join(_pct(v) for v in arms[a]["per_seed"]) for a in arms), *blank])
    rows.append(["training seeds", *(str(len(arms[a]["seeds"])) for a in arms), *blank])
    return rows


def table_text(cfg, s: dict) -> str:
    from jopat_rl.evaluation.tables import markdown_table

    tasks = utils.tasks(cfg)
    arms, base = s["arms"], s["baselines"]
    out = ["## Success rate (%), Table 3 layout", "",
           markdown_table(["Task", *arms, *base], _success_rows(tasks, arms, base)), ""]
    if s["differences"]:
        rows = [[arm, f"{100 * d['difference']:+.1f}", f"[{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]",
                 f"{100 * d['detectable']:.1f}", len(d["seeds"])] for arm, d in s["differences"].items()]
        out += [f"## Paired difference: {s['reference']} minus each arm (percentage points)", "",
                markdown_table(["arm", "difference", "95% interval", "detectable (80% power)", "seeds"], rows), ""]
    counts = s.get("counts") or {}
    if any(n for row in counts.values() for _, n in row.values()):
        rows = [[t, *(f"{counts[a][t][0]}/{counts[a][t][1]}" for a in counts)] for t in tasks]
        out += ["## Episodes played so far (successes / episodes, every training seed, finished or not)", "",
                markdown_table(["Task", *counts], rows), ""]
    if s["tracks"]:
        from recipes.common.report import track_table

        out += ["## Sampled tracks (held-out windows, mean over tasks and training seeds)", "",
                track_table(s["tracks"]), ""]
    return "\n".join(out)


def budget_text(cfg) -> str:
    d = cfg.data
    arms = ", ".join(f"{k} ({v.variant}{', video-pretrained' if v.pretrained else ''})" for k, v in cfg.arms.items())
    return (f"Tasks: {list(utils.tasks(cfg))}; {d.num_demos} demos per task (layouts of seed {d.seed}); "
            f"action-free videos: {d.videos_per_task} each of {list(d.video_tasks)} (used by pretrained arms). "
            f"Arms: {arms}. Training seeds {list(cfg.seeds)}; pretraining {cfg.pretrain.steps} x "
            f"{cfg.pretrain.batch_size}; finetuning {cfg.finetune.steps} x {cfg.finetune.batch_size}. Evaluation: "
            f"{cfg.eval.episodes} held-out episodes per task, seed and arm (layouts 0..{int(cfg.eval.episodes) - 1} "
            f"of MT1(task, seed={cfg.eval.layout_seed}), the same for every arm), at most "
            f"{cfg.eval.max_steps} steps. Intervals: {cfg.bootstrap.resamples} bootstrap resamples over training "
            f"seeds and episodes.")


def plot(cfg, s: dict, path: Path) -> Path | None:
    """Left: each arm's success with its 95% interval, one dot per training seed, the baselines as lines.
    Right: the paired difference of the reference arm against each other arm, with its 95% interval and
    the smallest difference the run could detect (80% power) as a shaded band around zero."""
    if not s["arms"]:
        return None
    diffs = s["differences"]
    fig, axes = _subplots(1, 2, (1.4 * len(s["arms"]) + 7, 3.8), gridspec_kw={"width_ratios": [3, 2]})
    ax = axes[0]
    names = list(s["arms"])
    means = [100 * s["arms"][a]["mean"] for a in names]
    lo = [m - 100 * s["arms"][a]["ci95"][0] for m, a in zip(means, names)]
    hi = [100 * s["arms"][a]["ci95"][1] - m for m, a in zip(means, names)]
    ax.bar(range(len(names)), means, yerr=[lo, hi], capsize=4, color="tab:blue", alpha=0.8)
    for i, a in enumerate(names):
        seeds = [100 * v for v in s["arms"][a]["per_seed"]]
        ax.plot([i] * len(seeds), seeds, "o", color="black", ms=3, label="training seed" if i == 0 else None)
    for b, v in s["baselines"].items():
        ax.axhline(100 * v["mean"], ls="--", lw=1, color="grey")
        ax.text(len(names) - 0.5, 100 * v["mean"], b, va="bottom", ha="right", fontsize=8)
    ax.set_xticks(range(len(names)), names, rotation=20)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{len(utils.tasks(cfg))} Meta-World tasks, {cfg.eval.episodes} episodes each; 95% bootstrap CI",
                 fontsize=10)
    ax = axes[1]
    if diffs:
        arms = list(diffs)
        y = list(range(len(arms)))[::-1]
        d = [100 * diffs[a]["difference"] for a in arms]
        err = [[v - 100 * diffs[a]["low"] for v, a in zip(d, arms)], [100 * diffs[a]["high"] - v for v, a in zip(d, arms)]]
        for yi, a in zip(y, arms):
            m = 100 * diffs[a]["detectable"]
            ax.fill_betweenx([yi - 0.3, yi + 0.3], -m, m, color="tab:orange", alpha=0.2, lw=0,
                             label="detectable (80% power)" if yi == y[0] else None)
        ax.errorbar(d, y, xerr=err, fmt="o", color="black", capsize=4, label="difference, 95% CI")
        ax.axvline(0, color="grey", lw=1)
        ax.set_yticks(y, [f"{a} ({len(diffs[a]['seeds'])} seeds)" for a in arms], fontsize=8)
        ax.set_xlabel(f"{s['reference']} minus arm (percentage points)")
        ax.legend(loc="lower right", fontsize=7)
        ax.set_title(f"paired difference of {s['reference']}", fontsize=10)
    else:
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def write_report(cfg, run_dir: Path) -> dict:
    s = summarise(cfg, run_dir)
    text = f"# JOPAT multi-task benchmark\n\n{budget_text(cfg)}\n\n{table_text(cfg, s)}"
    atomic_write_text(run_dir / "table.md", text)
    png = plot(cfg, s, run_dir / "benchmark.png")
    metrics = {
        "arms": {a: {k: v for k, v in r.items() if k != "success"} for a, r in s["arms"].items()},
        "differences": s["differences"], "reference_arm": s["reference"], "baselines": s["baselines"],
        "track_metrics": s["tracks"], "episodes_so_far": s["counts"],
        "job_wall_time_s": {a: {int(sd): utils.job_wall_time(utils.job_dir(run_dir, a, int(sd))) for sd in cfg.seeds}
                        for a in cfg.arms},
        "budget": budget_text(cfg), "files": {"table": str(run_dir / "table.md"), "plot": str(png) if png else None},
        "config": OmegaConf.to_container(cfg, resolve=True), **provenance(),
    }
    write_json(run_dir / "metrics.json", metrics)
    return {**metrics, "text": text}

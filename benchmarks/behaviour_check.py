"""Does a refactor change what the recipes compute? Record a fingerprint of two short recipe runs, compare two.

A fingerprint runs, from one checkout, the smoke quickstart (collect, tracks, pretrain, finetune, evaluate,
report) and a one-arm smoke benchmark with fixed seeds, and keeps what they computed: every logged
per-step loss term, the final weights (sha256 of the EMA state dict), the evaluated episodes (success
flags and lengths), the sampled-track metrics, the rollout video's frames, and the benchmark's
per-episode files, losses and track metrics. It also loads the quickstart checkpoint into that checkout's model and samples it
with a fixed generator: run ``--checkpoint`` with another checkout's file to check that a checkpoint
of one version loads into the other and predicts the same.

    # in the old and the new checkout (each from its repository root, in the project's venv)
    python benchmarks/behaviour_check.py record --out /tmp/old.json
    python benchmarks/behaviour_check.py record --out /tmp/new.json --checkpoint <old run>/finetune/checkpoints/ckpt_00000008.pt
    python benchmarks/behaviour_check.py compare /tmp/old.json /tmp/new.json

``compare`` requires the losses to agree within 1e-6 relative and everything else to be equal, and
prints each difference. The recipes are run through their command lines only, so the fingerprint does
not depend on the internal API of the checkout it measures.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

QUICKSTART = ["--smoke", "logger=csv", "pretrain.log_every=1", "finetune.log_every=1", "pretrain.steps=8",
              "finetune.steps=8", "eval.max_steps=40", "eval.episodes=2"]
ABLATE = ["--smoke", "select=[joint]", "seeds=[0]"]
REL_TOL = 1e-6


def _run(module: str, args: list[str], log: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    with open(log, "w") as f:
        proc = subprocess.run([sys.executable, "-m", module, *args], stdout=f, stderr=subprocess.STDOUT, env=env)
    if proc.returncode:
        raise SystemExit(f"{module} failed (exit {proc.returncode}); its log: {log}")


def _scalars(log_dir: Path) -> dict[str, list[float]]:
    """Every loss_* and loss scalar the csv logger wrote, by stage, in step order."""
    out = {}
    for path in sorted(log_dir.rglob("loss*.csv")):
        with open(path) as f:
            out[str(path.relative_to(log_dir))] = [float(v) for _, v in csv.reader(f)]
    return out


def _state_sha(state: dict) -> str:
    import torch

    h = hashlib.sha256()
    for k in sorted(state):
        v = state[k]
        if isinstance(v, torch.Tensor):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _video_sha(path: Path) -> str | None:
    if not path.exists():
        return None
    import av

    h = hashlib.sha256()
    with av.open(str(path)) as container:
        for frame in container.decode(video=0):
            h.update(frame.to_ndarray(format="rgb24").tobytes())
    return h.hexdigest()


def _predict_sha(checkpoint: Path) -> dict:
    """This checkout's model, built from the checkpoint's config, with its EMA weights loaded strictly,
    sampled with a fixed generator on fixed frames."""
    import torch

    from jopat_rl import JOPATConfig
    from jopat_rl.modules import JOPATWorldModel

    payload = torch.load(checkpoint, map_location="cpu", weights_only=True)
    model = JOPATWorldModel(JOPATConfig.from_dict(payload["config"]))
    state = {k.removeprefix("module."): v for k, v in payload["ema"]["state"].items()}
    state = {k: v for k, v in state.items() if not k.startswith("target_encoder.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("target_encoder.")]
    if missing or unexpected:
        raise SystemExit(f"{checkpoint}: missing {missing[:5]}, unexpected {unexpected[:5]}")
    model.eval()
    g = torch.Generator().manual_seed(0)
    s = model.cfg.image_size
    frames = torch.randint(0, 256, (2, model.cfg.obs_history, 3, s, s), dtype=torch.uint8, generator=g)
    out = model.predict(frames, generator=torch.Generator().manual_seed(1))
    return {k: _state_sha({k: v}) for k, v in sorted(out.items())}


def record(out_path: Path, checkpoint: Path | None) -> None:
    work = Path(tempfile.mkdtemp(prefix="behaviour_check_"))
    qs = work / "qs"
    _run("recipes.quickstart.main", [*QUICKSTART, f"run_dir={qs}", f"work_dir={work / 'cache'}"], work / "qs.log")
    ab = work / "ablate"
    _run("recipes.ablate.main", [*ABLATE, f"run_dir={ab}", f"work_dir={work / 'cache'}"], work / "ablate.log")
    import torch

    ckpts = sorted((qs / "finetune" / "checkpoints").glob("ckpt_*.pt"))
    metrics = json.loads((qs / "metrics.json").read_text())
    episodes = {str(p.relative_to(ab)): json.loads(p.read_text())["episodes"]
                for p in sorted(ab.rglob("episodes/*.json")) + sorted((ab / "baselines").rglob("*.json"))}
    histories = {str(p.relative_to(ab)): [{k: v for k, v in row.items() if k.startswith("loss")}
                                          for row in json.loads(p.read_text())]
                 for p in sorted(ab.rglob("*_history.json"))}
    fp = {
        "quickstart_losses": _scalars(qs / "logs"),
        "quickstart_ema_sha256": _state_sha(torch.load(ckpts[-1], weights_only=True)["ema"]["state"]),
        "quickstart_results": {k: {f: v[f] for f in ("success_flags", "lengths")}
                               for k, v in metrics["results"].items()},
        "quickstart_track_metrics": metrics["track_metrics"],
        "quickstart_rollout_frames_sha256": _video_sha(qs / "rollout.mp4"),
        "quickstart_predict": _predict_sha(ckpts[-1]),
        "ablate_episodes": episodes,
        "ablate_losses": histories,
        "ablate_track_metrics": {str(p.relative_to(ab)): json.loads(p.read_text())
                                 for p in sorted(ab.rglob("track_metrics.json"))},
        "ablate_ema_sha256": {str(p.relative_to(ab)): _state_sha(torch.load(p, weights_only=True)["ema"]["state"])
                              for p in sorted(ab.rglob("ckpt_*.pt"))},
        "run_dir": str(work),
    }
    if checkpoint is not None:
        fp["foreign_checkpoint_predict"] = _predict_sha(checkpoint)
    out_path.write_text(json.dumps(fp, indent=1, sort_keys=True))
    print(f"wrote {out_path} (runs in {work})")


def _close(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b) <= REL_TOL * max(abs(a), abs(b), 1e-12)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    return a == b


def compare(a_path: Path, b_path: Path) -> int:
    a, b = json.loads(a_path.read_text()), json.loads(b_path.read_text())
    bad = 0
    for key in sorted(set(a) | set(b)):
        if key == "run_dir" or key == "foreign_checkpoint_predict":
            continue
        same = _close(a.get(key), b.get(key))
        bad += not same
        print(f"{'same' if same else 'DIFFERENT':9s} {key}")
    if "foreign_checkpoint_predict" in b:
        same = b["foreign_checkpoint_predict"] == a["quickstart_predict"]
        bad += not same
        print(f"{'same' if same else 'DIFFERENT':9s} {b_path.name}'s model on {a_path.name}'s checkpoint")
    n = sum(len(v) for v in a["quickstart_losses"].values())
    print(f"{'all equal' if not bad else f'{bad} differ'}; {n} per-step loss values compared at {REL_TOL} relative")
    return 1 if bad else 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--checkpoint", type=Path, help="a quickstart checkpoint of another checkout, to load here")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = p.parse_args()
    if args.cmd == "record":
        record(args.out, args.checkpoint)
    else:
        raise SystemExit(compare(args.a, args.b))


if __name__ == "__main__":
    main()

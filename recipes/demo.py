"""Smallest end-to-end JOPAT run: build the tiny model, overfit a batch, sample an action chunk.

    python recipes/demo.py [--steps 300] [--out runs/demo]

It trains ``JOPATLoss`` on a fixed synthetic batch (no simulator or download needed),
prints the loss terms with a progress bar, samples a chunk with 10 DDIM steps, compares it
with the target, and writes ``loss.png`` and ``metrics.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch
from tqdm import tqdm

from jopat_rl import JOPATConfig
from jopat_rl.data.synthetic import make_synthetic_batch
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.objectives import JOPATLoss


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/demo")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.batch < 1:
        parser.error("--steps and --batch must be positive")

    torch.manual_seed(args.seed)
    cfg = JOPATConfig.tiny()
    model = JOPATWorldModel(cfg)
    batch = make_synthetic_batch(cfg, args.batch, seed=args.seed)
    model.action_norm.fit(batch["action_chunk"])
    loss_fn = JOPATLoss(model)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=cfg.weight_decay, betas=cfg.adam_betas)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"tiny JOPAT: {n_params:,} parameters, tokens {cfg.num_tokens}")

    history = []
    t0 = time.perf_counter()
    bar = tqdm(range(args.steps), desc="train", unit="step")
    for _ in bar:
        out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        history.append({k: float(v) for k, v in out.items()} | {"loss": float(total)})
        bar.set_postfix(loss=f"{float(total):.3f}", vis_acc=f"{float(out['visibility_accuracy']):.2f}")
    train_s = time.perf_counter() - t0

    model.eval()
    t0 = time.perf_counter()
    sample = model.predict(batch["pixels_history"][:1], generator=torch.Generator().manual_seed(0))
    sample_ms = (time.perf_counter() - t0) * 1e3
    err = (sample["action"] - batch["action_chunk"][:1]).abs()
    first, last = history[0]["loss"], sum(h["loss"] for h in history[-10:]) / min(10, len(history))
    metrics = {
        "steps": args.steps,
        "train_seconds": round(train_s, 1),
        "loss_first": round(first, 4),
        "loss_last10_mean": round(last, 4),
        "chunk_sample_ms": round(sample_ms, 1),
        "action_abs_error_mean": round(float(err.mean()), 4),
        "action_chunk_shape": list(sample["action"].shape[1:]),
    }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "metrics.json"), "w") as f:
        json.dump({"summary": metrics, "history": history}, f, indent=1)
    _plot(history, os.path.join(args.out, "loss.png"))

    print("\nsampled action chunk (first 4 of 19 steps) vs target:")
    for t in range(4):
        got = " ".join(f"{v:+.2f}" for v in sample["action"][0, t].tolist())
        want = " ".join(f"{v:+.2f}" for v in batch["action_chunk"][0, t].tolist())
        print(f"  t={t}: {got}   target {want}")
    print("\n" + "\n".join(f"{k:>24}: {v}" for k, v in metrics.items()))
    print(f"wrote {args.out}/metrics.json and {args.out}/loss.png")
    return metrics


def _plot(history, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in ("loss", "loss_action", "loss_latent", "loss_track", "loss_visibility"):
        ax.plot([h[key] for h in history], label=key, lw=1.5 if key == "loss" else 1)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title("JOPAT tiny: overfitting one batch")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()

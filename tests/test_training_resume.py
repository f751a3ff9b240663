"""A training run killed with SIGKILL and resumed gives exactly the losses of an uninterrupted run."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

DRIVER = textwrap.dedent("""
    import os, sys, time, torch
    sys.path.insert(0, {root!r})
    torch.set_num_threads(1)
    from jopat_rl import JOPATConfig
    from jopat_rl.modules import JOPATWorldModel
    from jopat_rl.training import TrainConfig, train, seed_everything
    from recipes.common.builders import make_synthetic_sampler
    run_dir, slow = sys.argv[1], float(sys.argv[2])
    seed_everything(0)
    cfg = JOPATConfig.tiny(depth=1)
    model = JOPATWorldModel(cfg)
    base = make_synthetic_sampler(cfg, 16, 4)
    model.action_norm.fit(base.data["action_chunk"])
    def sample():
        time.sleep(slow)  # lets the test kill the run between checkpoints
        return base()
    tc = TrainConfig(steps=16, lr=1e-3, warmup_steps=4, schedule="cosine", ckpt_every=6, keep_last=2,
                     ema_decay=0.9, seed=0)
    res = train(model, sample, tc, run_dir, progress=False)
    torch.save({{k: v for k, v in res.ema.module.state_dict().items()}}, os.path.join(run_dir, "ema_final.pt"))
""")


def _run(script, run_dir, slow=0.0, **kw):
    return subprocess.Popen([sys.executable, str(script), str(run_dir), str(slow)], cwd=ROOT, **kw)


def test_sigkill_then_resume_gives_identical_losses(tmp_path):
    script = tmp_path / "driver.py"
    script.write_text(DRIVER.format(root=str(ROOT)))
    ref, killed = tmp_path / "uninterrupted", tmp_path / "killed"
    assert _run(script, ref).wait(timeout=300) == 0

    proc = _run(script, killed, slow=0.25)
    ckpt = killed / "checkpoints" / "ckpt_00000006.pt"
    deadline = time.time() + 240
    while not ckpt.exists():
        assert proc.poll() is None, "the run ended before its first checkpoint"
        assert time.time() < deadline
        time.sleep(0.05)
    time.sleep(0.8)  # a few steps past the checkpoint, then a hard kill
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not (killed / "checkpoints" / "ckpt_00000016.pt").exists()

    assert _run(script, killed).wait(timeout=300) == 0
    a = json.loads((ref / "train_history.json").read_text())
    b = json.loads((killed / "train_history.json").read_text())
    assert len(a) == len(b) == 16
    assert [r["loss"] for r in a] == [r["loss"] for r in b]  # bit-identical losses
    assert a == b
    ea, eb = torch.load(ref / "ema_final.pt"), torch.load(killed / "ema_final.pt")
    assert all(torch.equal(ea[k], eb[k]) for k in ea)

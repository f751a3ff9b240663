"""DDP on 2 gloo CPU processes (torchrun): gradients are synchronised across ranks and match one
process that sees the same global batch (the two rank sub-batches, gradient-averaged)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

COMMON = textwrap.dedent("""
    import json, os, sys, torch
    sys.path.insert(0, {root!r})
    torch.set_num_threads(1)
    from jopat_rl import JOPATConfig
    from jopat_rl.data.synthetic import make_synthetic_batch
    from jopat_rl.modules import JOPATWorldModel
    from jopat_rl.objectives import JOPATLoss
    from jopat_rl.training import LossWrapper

    WORLD, PER_RANK, STEPS = 2, 3, 3

    def setup():
        torch.manual_seed(0)
        cfg = JOPATConfig.tiny(depth=1)
        model = JOPATWorldModel(cfg)
        batch = make_synthetic_batch(cfg, WORLD * PER_RANK, seed=1)
        # half of each rank's sub-batch is action-free: the action branch must still sync
        batch["is_action_free"] = torch.tensor([False, True, False] * WORLD)
        model.action_norm.fit(batch["action_chunk"])
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        return model, batch, opt

    def sub(batch, r):
        return batch[r * PER_RANK:(r + 1) * PER_RANK]

    def flat_grad(model):
        return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                          for p in model.parameters() if p.requires_grad])
""")

DDP = COMMON + textwrap.dedent("""
    from jopat_rl.training import init_distributed, wrap_ddp, cleanup_distributed
    info = init_distributed("gloo")
    assert info.world_size == WORLD and info.backend == "gloo"
    model, batch, opt = setup()
    ddp = wrap_ddp(LossWrapper(JOPATLoss(model)), info)
    out = {{"loss": [], "grads": []}}
    for step in range(STEPS):
        torch.manual_seed(1000 * step + info.rank)   # each rank draws its own noise / timesteps
        total, _ = ddp(sub(batch, info.rank))
        opt.zero_grad()
        total.backward()
        out["loss"].append(float(total))
        out["grads"].append(flat_grad(model).tolist())
        opt.step()
    out["params"] = torch.cat([p.detach().reshape(-1) for p in model.parameters()]).tolist()
    json.dump(out, open(os.path.join(sys.argv[1], f"rank{{info.rank}}.json"), "w"))
    cleanup_distributed()
""")

SINGLE = COMMON + textwrap.dedent("""
    model, batch, opt = setup()
    loss = LossWrapper(JOPATLoss(model))
    out = {{"grads": [], "local": []}}
    for step in range(STEPS):
        opt.zero_grad()
        local = []
        for r in range(WORLD):                      # one process, the same global batch
            torch.manual_seed(1000 * step + r)
            total, _ = loss(sub(batch, r))
            (total / WORLD).backward()
            local.append(total.item())
        out["local"].append(local)
        out["grads"].append(flat_grad(model).tolist())
        opt.step()
    out["params"] = torch.cat([p.detach().reshape(-1) for p in model.parameters()]).tolist()
    json.dump(out, open(os.path.join(sys.argv[1], "single.json"), "w"))
""")


def test_ddp_two_gloo_processes_match_one_process(tmp_path):
    (tmp_path / "ddp.py").write_text(DDP.format(root=str(ROOT)))
    (tmp_path / "single.py").write_text(SINGLE.format(root=str(ROOT)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=0",
           "--rdzv-backend=c10d", "--rdzv-endpoint=127.0.0.1:0", str(tmp_path / "ddp.py"), str(tmp_path)]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    p = subprocess.run([sys.executable, str(tmp_path / "single.py"), str(tmp_path)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    single = json.loads((tmp_path / "single.json").read_text())
    # the ranks saw different data (different local losses) ...
    assert r0["loss"][0] != r1["loss"][0]
    assert r0["loss"][0] == pytest.approx(single["local"][0][0], abs=1e-5)
    for step in range(3):
        g0, g1, gs = (torch.tensor(x["grads"][step]) for x in (r0, r1, single))
        # ... yet hold the same, averaged gradient: synchronised
        assert torch.allclose(g0, g1, atol=1e-7), f"step {step}: rank gradients differ"
        assert torch.allclose(g0, gs, atol=1e-5, rtol=1e-4), f"step {step}: DDP vs single process"
        assert g0.abs().sum() > 0
    p0, ps = torch.tensor(r0["params"]), torch.tensor(single["params"])
    assert torch.allclose(p0, torch.tensor(r1["params"]), atol=1e-7)
    assert torch.allclose(p0, ps, atol=1e-5)


@pytest.mark.slow
def test_pretrain_recipe_under_torchrun_gloo(tmp_path):
    """The same recipe as the single-process run, as 2 CPU processes (synthetic data to stay short)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--rdzv-backend=c10d",
           "--rdzv-endpoint=127.0.0.1:0", "recipes/pretrain/main.py", "--smoke", "ddp.backend=gloo",
           "data.kind=synthetic", "data.num_samples=8", f"run_dir={tmp_path}/run", f"work_dir={tmp_path}/cache"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["world_size"] == 2 and m["steps"] == 4

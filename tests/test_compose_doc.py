"""docs/compose.md's script, run as a user would copy it: the page's python block, written to a file and run
with --smoke in its own interpreter (the evaluator's worker processes import it)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def compose_script() -> str:
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "compose.md").read_text(), flags=re.S)
    assert len(blocks) == 1, f"docs/compose.md: expected one python block, found {len(blocks)}"
    return blocks[0]


def test_the_script_uses_the_library_parts_and_no_recipe():
    script = compose_script()
    for part in ("MetaWorldExpertSource", "make_train_data", "JOPATWorldModel", "JOPATLoss", "torch.optim.AdamW",
                 "make_jopat_policy", "Collector", "evaluate("):
        assert part in script, f"docs/compose.md's script does not show {part}"
    assert "recipes" not in script


def test_the_compose_script_trains_collects_and_evaluates(tmp_path):
    path = tmp_path / "train_metaworld.py"
    path.write_text(compose_script())
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(path), "--smoke"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert re.search(r"step 0: loss \d+\.\d+", proc.stdout), proc.stdout[-2000:]
    assert "rollout success:" in proc.stdout
    assert "TaskResult(task='button-press-topdown-v3', episodes=2," in proc.stdout, proc.stdout[-2000:]

"""The benchmark's job bookkeeping (recipes/ablate/utils.py): job claims shared by several processes, and the
per-job wall-time record that survives interruptions."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from recipes.ablate import utils

PROV = {"commit": "abc1234", "machine": "test machine", "command": "pytest"}


def test_a_live_claim_is_respected_and_a_dead_one_taken_over(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / ".claim").write_text(str(live.pid))
        with utils.claim(tmp_path) as mine:
            assert not mine and (tmp_path / ".claim").read_text() == str(live.pid)
    finally:
        live.kill()
        live.wait()
    with utils.claim(tmp_path) as mine:  # its process is gone: taken over, and released on exit
        assert mine
    assert not (tmp_path / ".claim").exists()


def test_wall_time_adds_up_over_an_interrupted_run_and_its_resume(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with utils.wall_time_record(tmp_path, PROV):
            raise KeyboardInterrupt  # e.g. Ctrl-C during training
    first = json.loads((tmp_path / "wall_time.json").read_text())
    assert [r["finished"] for r in first["runs"]] == [False] and first["runs"][0]["commit"] == "abc1234"
    with utils.wall_time_record(tmp_path, {**PROV, "commit": "def5678"}):
        pass
    rec = json.loads((tmp_path / "wall_time.json").read_text())
    assert [(r["finished"], r["commit"]) for r in rec["runs"]] == [(False, "abc1234"), (True, "def5678")]
    assert rec["seconds"] == pytest.approx(sum(r["seconds"] for r in rec["runs"]))
    assert utils.job_wall_time(tmp_path) == rec["seconds"]
    with utils.wall_time_record(tmp_path, PROV):  # a later pass over the finished job adds nothing
        pass
    assert json.loads((tmp_path / "wall_time.json").read_text()) == rec
    assert utils.job_wall_time(tmp_path / "elsewhere") is None

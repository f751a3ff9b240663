"""Housekeeping a user notices (issue 25): run scratch buffers are deleted, killed saves leave the old
or the new model and no hidden temps."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from jopat_rl.atomic import atomic_directory, recover_directory
from jopat_rl.data.builder import run_scratch

ROOT = Path(__file__).resolve().parents[1]
DEAD = 999_999_999  # no such pid


def test_a_runs_scratch_is_deleted_when_the_run_ends(tmp_path):
    code = ("import sys; from jopat_rl.data.builder import run_scratch; d = run_scratch(sys.argv[1]); "
            "(d / 'frames').mkdir(); (d / 'frames' / 'x.memmap').write_bytes(b'0' * 4096); print(d)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    made = Path(out.stdout.strip())
    assert made.parent == tmp_path / "scratch" and not made.exists()
    assert list((tmp_path / "scratch").iterdir()) == []


def test_dead_runs_scratch_is_swept_at_start_live_runs_kept(tmp_path):
    dead = tmp_path / "scratch" / f"run-{DEAD}-abc"
    live = tmp_path / "scratch" / f"run-{os.getppid()}-def"  # the pytest runner's parent: alive
    for d in (dead, live):
        (d / "frames").mkdir(parents=True)
    mine = run_scratch(tmp_path)
    assert not dead.exists() and live.exists() and mine.is_dir()


def _model(path: Path, text: str) -> None:
    with atomic_directory(path) as tmp:
        (tmp / "config.json").write_text(text)


class Killed(BaseException):
    """Stands in for SIGKILL: nothing after it runs (no cleanup is tested, the files left are)."""


def _kill_between_renames(monkeypatch, path: Path) -> None:
    """Save a new model, killed after the old one is moved aside and before the new one is moved in."""
    real = os.replace
    calls = []

    def replace(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # the second rename: tmp -> path
            raise Killed
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr("shutil.rmtree", lambda *a, **k: None)  # a killed process runs no finally
    with pytest.raises(Killed):
        _model(path, "new")
    monkeypatch.undo()


def test_a_save_killed_between_its_renames_leaves_the_old_model(tmp_path, monkeypatch):
    path = tmp_path / "model"
    _model(path, "old")
    _kill_between_renames(monkeypatch, path)
    assert not path.exists()  # what a reader would find on the base code: no model at all
    hidden = sorted(p.name for p in tmp_path.iterdir())
    assert len(hidden) == 2 and all(h.startswith(".model.") and h.endswith(".tmp") for h in hidden)
    # the killed writer's pid is this process's: pretend it died by renaming its temps to a dead pid
    for p in tmp_path.iterdir():
        p.rename(p.with_name(p.name.replace(f".{os.getpid()}.", f".{DEAD}.")))
    recover_directory(path)  # what the next reader or save does
    assert (path / "config.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no hidden temps left


def test_the_next_save_recovers_and_sweeps_killed_saves_temps(tmp_path):
    path = tmp_path / "model"
    (tmp_path / f".model.old.{DEAD}.k1.tmp" / "model").mkdir(parents=True)  # killed between renames
    (tmp_path / f".model.old.{DEAD}.k1.tmp" / "model" / "config.json").write_text("old")
    (tmp_path / f".model.{DEAD}.k2.tmp").mkdir()  # killed while writing
    (tmp_path / ".model.abcd1234.tmp").mkdir()  # a temp of the old naming, no pid: its writer is gone
    live = tmp_path / f".model.{os.getppid()}.k3.tmp"
    live.mkdir()  # a live writer's: kept
    _model(path, "new")
    assert (path / "config.json").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["model", live.name])


def test_evaluating_the_scripted_expert_prints_no_spurious_warnings():
    """``make demo``'s evaluation of the scripted expert: no torchrl FutureWarning about an InitTracker the
    expert does not need, no Meta-World "Constant(s) may be too high" per step; the episodes are unchanged
    by the filter (it only hides a message)."""
    import warnings

    os.environ.setdefault("MUJOCO_GL", "egl")
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.evaluation import evaluate
    from jopat_rl.experts import make_metaworld_expert

    def state_only(task, seed):
        return make_metaworld_env(task, seed, pixels=False)

    task = "pick-place-v3"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = evaluate({task: make_metaworld_expert(task)}, state_only, episodes=2, seeds=[0])
    texts = [str(w.message) for w in caught]
    assert not [t for t in texts if "auto_register_policy_transforms" in t], texts
    assert not [t for t in texts if "may be too high" in t], texts
    assert report[task].successes == 2


def test_reading_a_model_directory_recovers_a_save_killed_between_its_renames(tmp_path):
    """The next reader, not only the next save, finds the old model (``read_pretrained`` recovers first)."""
    import torch

    from jopat_rl import JOPATConfig
    from jopat_rl.model_directory import read_pretrained
    from jopat_rl.modules import JOPATWorldModel

    path = tmp_path / "model"
    torch.manual_seed(0)
    JOPATWorldModel(JOPATConfig.tiny(depth=1)).save_pretrained(path)
    aside = tmp_path / f".model.old.{DEAD}.k1.tmp"
    aside.mkdir()
    path.rename(aside / "model")  # killed after the old folder was moved aside, before the new one moved in
    saved = read_pretrained(path)
    assert saved["config"]["depth"] == 1 and (path / "model.safetensors").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]

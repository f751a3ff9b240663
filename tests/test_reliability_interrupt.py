"""Interrupted work: SIGKILL a demonstration collection mid-way, rerun, and check by counts and
checksums that nothing was lost, duplicated or corrupted. (Track extraction: the same protocol is
``tests/test_track_cache.py::test_killed_extraction_resumes_without_corrupt_or_duplicate_entries``.)"""
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jopat_rl  # noqa: E402

REPO = Path(jopat_rl.__file__).resolve().parents[1]
N = 5

SCRIPT = textwrap.dedent("""
    import os, sys
    os.environ.setdefault("MUJOCO_GL", "egl")
    from functools import partial
    from jopat_rl.data.collect import collect_demos
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.experts import make_metaworld_expert
    collect_demos(partial(make_metaworld_env, "reach-v3", image_size=32), make_metaworld_expert("reach-v3"),
                  sys.argv[1], num_episodes=int(sys.argv[2]), fps=80, progress=False)
""")


def _run(script, root, n):
    env = dict(os.environ, PYTHONPATH=str(REPO), HF_HUB_OFFLINE="1")
    return subprocess.Popen([sys.executable, str(script), str(root), str(n)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _episodes(root):
    """{episode_seed: sha256 of (actions, frames, states)} and the episode count of a dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{Path(root).name}", root=root)
    hf = ds.hf_dataset.with_format("numpy")
    eps = np.asarray(hf["episode_index"]).reshape(-1)
    seeds = np.asarray(hf["episode_seed"]).reshape(-1)
    act, state = np.stack(hf["action"]), np.stack(hf["observation.state"])
    out = {}
    for e in np.unique(eps):
        rows = np.flatnonzero(eps == e)
        h = hashlib.sha256(act[rows].tobytes() + state[rows].tobytes())
        for r in rows[[0, len(rows) // 2, -1]]:  # decode a few frames too: the images must be readable
            h.update(np.asarray(ds[int(r)]["observation.images.main"]).tobytes())
        assert len(set(seeds[rows].tolist())) == 1
        assert int(seeds[rows][0]) not in out, "an episode seed appears twice"
        out[int(seeds[rows][0])] = (len(rows), h.hexdigest())
    assert ds.num_episodes == len(out) == len(np.unique(eps))
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted collection of the same N episodes (same seeds)."""
    d = tmp_path_factory.mktemp("ref")
    script = d / "collect.py"
    script.write_text(SCRIPT)
    p = _run(script, d / "reference", N)
    assert p.wait(timeout=300) == 0, p.communicate()[1][-2000:]
    ref = _episodes(d / "reference")
    assert len(ref) == N
    return ref


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.3, 0.7])
def test_sigkill_during_collection_then_rerun_resumes_exactly(tmp_path, reference, delay):
    script = tmp_path / "collect.py"
    script.write_text(SCRIPT)
    root = tmp_path / "killed"
    p = _run(script, root, N)
    sidecar = root / "meta" / "jopat_collect.json"
    deadline = time.time() + 240
    while time.time() < deadline and p.poll() is None:
        if sidecar.exists():
            try:
                if json.loads(sidecar.read_text())["next_attempt"] >= 2:
                    break
            except (ValueError, KeyError):
                pass
        time.sleep(0.05)
    time.sleep(delay)  # land at different points of the next episode (rollout, frame writes, finalize)
    assert p.poll() is None, "collection finished before it could be killed"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL

    p = _run(script, root, N)  # the rerun
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-3000:]
    resumed = _episodes(root)
    assert sorted(resumed) == sorted(reference), (sorted(resumed), sorted(reference))
    for seed, (length, digest) in reference.items():
        assert resumed[seed] == (length, digest), f"episode seed {seed} differs from the uninterrupted run"

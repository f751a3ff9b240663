import os

os.environ.setdefault("MUJOCO_GL", "egl")

from functools import partial  # noqa: E402

import pytest  # noqa: E402

from jopat_rl.envs.metaworld import make_metaworld_env  # noqa: E402
from jopat_rl.evaluation import evaluate, suite_table, wilson_interval  # noqa: E402
from jopat_rl.experts import make_metaworld_expert  # noqa: E402


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(9, 10)
    assert lo == pytest.approx(0.5958, abs=1e-3) and hi == pytest.approx(0.9821, abs=1e-3)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-3)
    lo, hi = wilson_interval(50, 100)
    assert (lo + hi) / 2 == pytest.approx(0.5) and hi - lo == pytest.approx(0.1923, abs=1e-3)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_suite_table_layout():
    text = suite_table({"A": {"Spatial": 1.0, "Object": 0.5, "Goal": 0.0, "Long": 0.5}, "B": {"Spatial": 0.2}})
    lines = text.splitlines()
    assert lines[0] == "| Method | Spatial SR | Object SR | Goal SR | Long SR | Average SR |"
    assert lines[2] == "| A | 100.0 | 50.0 | 0.0 | 50.0 | 50.0 |"
    assert lines[3] == "| B | 20.0 | - | - | - | 20.0 |"


def test_expert_vs_random_on_metaworld(tmp_path):
    factory = partial(make_metaworld_env, pixels=False)
    report = evaluate({"reach-v3": make_metaworld_expert("reach-v3")}, factory, episodes=3, seeds=[0, 1])
    r = report["reach-v3"]
    assert r.episodes == 6 and r.successes == 6 and r.mean_length < 200
    rand = evaluate("random", partial(make_metaworld_env, pixels=False, max_steps=100), episodes=2, seeds=[0],
                    tasks=["push-v3"])
    assert rand["push-v3"].successes == 0 and rand["push-v3"].mean_length == 100
    table = report.table()
    assert "reach-v3" in table and "6/6" in table
    row = report.suite_table({"Spatial": ["reach-v3"]}, method="expert")
    assert "| expert | 100.0 | - | - | - | 100.0 |" in row


def test_videos_are_written(tmp_path):
    report = evaluate({"reach-v3": make_metaworld_expert("reach-v3")}, partial(make_metaworld_env, image_size=32),
                      episodes=1, seeds=[0], video_dir=tmp_path)
    assert report["reach-v3"].successes == 1
    files = list(tmp_path.glob("*.mp4"))
    assert len(files) == 1 and files[0].stat().st_size > 1000
    import av

    with av.open(str(files[0])) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert n >= report["reach-v3"].lengths[0]


def test_missing_policy_is_reported():
    with pytest.raises(KeyError, match="no policy"):
        evaluate({"reach-v3": make_metaworld_expert("reach-v3")}, make_metaworld_env, tasks=["push-v3"])

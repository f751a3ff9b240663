"""Paired evaluation and its statistics, against independent references.

* :func:`first_episodes` (envs batched in a SerialEnv) gives, episode by episode, what each env
  gives when rolled out alone: the scripted expert is deterministic, so success and length match.
* :func:`bootstrap_mean` with one seed and one task is a binomial proportion: its interval agrees
  with the Wilson interval; a paired difference of an arm with itself is exactly zero.
* Two arms evaluated by :func:`evaluate` on the same specs pair through :func:`success_array`: the
  array holds each report's per-episode flags in spec order, and mismatched reports are refused.
* The task index reaches the policy: windows carry it, and the eval env writes it.
"""

import os
from functools import partial

import pytest
import torch

from jopat_rl.evaluation import (
    bootstrap_mean,
    first_episodes,
    minimum_detectable_difference,
    paired_difference,
    success_array,
    wilson_interval,
)

os.environ.setdefault("MUJOCO_GL", "egl")


def test_batched_first_episodes_equal_single_env_rollouts():
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.experts import make_metaworld_expert

    task = "drawer-close-v3"
    factory = partial(make_metaworld_env, seed=1000, pixels=False)
    batched = first_episodes(make_metaworld_expert(task), factory, task, [0, 3, 7], max_steps=60, key="layout")
    for ep in batched:
        env = factory(task=task, layout=ep.episode)
        td = env.rollout(60, make_metaworld_expert(task), break_when_any_done=True)
        env.close()
        success = bool(td["next", "success"].any())
        assert (ep.success, ep.length) == (success, td.batch_size[0]), ep


def test_first_episode_of_a_flag_sequence():
    from jopat_rl.evaluation.paired import _first_episode

    done = torch.tensor([False, False, True, False, True])
    assert _first_episode(torch.tensor([False, True, False, False, True]), done) == (True, 3)
    assert _first_episode(torch.tensor([False, False, False, True, True]), done) == (False, 3)
    assert _first_episode(torch.zeros(4, dtype=torch.bool), torch.zeros(4, dtype=torch.bool)) == (False, 4)


def test_bootstrap_interval_of_one_seed_matches_wilson():
    x = torch.zeros(1, 1, 200, dtype=torch.bool)
    x[..., :70] = True  # 35%
    mean, lo, hi = bootstrap_mean(x, resamples=20_000)
    wlo, whi = wilson_interval(70, 200)
    assert mean == pytest.approx(0.35)
    assert lo == pytest.approx(wlo, abs=0.015) and hi == pytest.approx(whi, abs=0.015)


def test_seed_variance_widens_the_interval():
    """Seeds that disagree (0% and 100%) give a wide interval; a seed-blind bootstrap would not."""
    x = torch.zeros(3, 2, 30, dtype=torch.bool)
    x[0] = True
    _, lo, hi = bootstrap_mean(x, resamples=5000)
    assert hi - lo > 0.6


def test_paired_difference_of_an_arm_with_itself_is_zero_and_detectable_difference_formula():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(3, 6, 30, generator=g) < 0.4
    d = paired_difference(a, a.clone(), resamples=1000)
    assert d["difference"] == 0 and d["low"] == 0 and d["high"] == 0 and d["se"] == 0
    b = torch.rand(3, 6, 30, generator=g) < 0.4
    d = paired_difference(a, b, resamples=4000)
    assert d["low"] < d["difference"] < d["high"]
    assert d["detectable"] == pytest.approx((1.959964 + 0.841621) * d["se"], rel=1e-5)
    assert minimum_detectable_difference(0.1, alpha=0.05, power=0.5) == pytest.approx(0.1959964, rel=1e-5)
    with pytest.raises(ValueError, match="same"):
        paired_difference(a, b[:2])
    with pytest.raises(ValueError, match=r"\[seeds, tasks, episodes\]"):
        bootstrap_mean(a[0])


def test_two_arms_of_the_evaluator_pair_through_success_array(one_thread):
    from jopat_rl.envs.metaworld import make_metaworld_env
    from jopat_rl.evaluation import EvalReport, TaskResult, episode_specs, evaluate
    from jopat_rl.experts import make_metaworld_expert

    specs = episode_specs(["reach-v3"], seeds=[0], episodes=3, max_steps=100)
    expert = evaluate({"reach-v3": make_metaworld_expert("reach-v3")}, partial(make_metaworld_env, pixels=False),
                      specs, progress=False, preload=["jopat_rl.envs.metaworld"])
    assert expert["reach-v3"].success_flags == [True, True, True]
    worse = EvalReport({"reach-v3": TaskResult.from_episodes("reach-v3", [True, False, False], [50, 100, 100])})
    a, b = success_array([expert, expert]), success_array([worse, worse])
    assert a.shape == b.shape == (2, 1, 3) and a.dtype == torch.bool
    assert b[0, 0].tolist() == [True, False, False]  # the episodes in spec order
    d = paired_difference(a, b, resamples=500)
    assert d["difference"] == pytest.approx(2 / 3)
    short = EvalReport({"reach-v3": TaskResult.from_episodes("reach-v3", [True], [50])})
    with pytest.raises(ValueError, match="same number of episodes"):
        success_array([expert, short])
    with pytest.raises(KeyError, match="no result for tasks"):
        success_array([expert], tasks=["push-v3"])


def test_windows_and_eval_env_carry_the_task_index():
    from tensordict import TensorDict

    from jopat_rl import JOPATConfig
    from jopat_rl.data.windows import WindowSpec, build_window_samples
    from recipes.common.builders import make_eval_env_factory

    cfg = JOPATConfig.tiny(task_conditioning="embedding", task_names=("reach-v3", "drawer-close-v3"))
    ep = TensorDict({"pixels": torch.zeros(30, 3, 8, 8, dtype=torch.uint8), "action": torch.randn(30, 4)}, [30])
    s = build_window_samples(ep, None, WindowSpec.from_config(cfg), task_index=1)
    assert s["task_index"].dtype == torch.long and (s["task_index"] == 1).all()
    env = make_eval_env_factory(cfg, "corner", 5, layout_seed=1000)(task="drawer-close-v3", layout=2)
    try:
        td = env.rollout(2)
        assert td["task_index"].tolist() == [1, 1] and env.base_env.current_layout == 2
    finally:
        env.close()
    with pytest.raises(KeyError, match="task_names"):
        make_eval_env_factory(cfg, "corner", 5)(task="push-v3", seed=0)

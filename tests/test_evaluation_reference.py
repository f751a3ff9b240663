"""The episodes of every evaluation path and of the LeRobot plugin's ``select_action`` stay those of the code
before the evaluator and the chunk executor were made one (issue 23, item 4).

The references below were produced by the code before that redesign (the three evaluators
``evaluation/loop.py``, ``evaluation/paired.py``, ``evaluation/parallel.py`` and the plugin's own action
queue), with this file's set-up: a tiny ``JOPATWorldModel`` after ``torch.manual_seed(0)``, one torch thread,
Meta-World ``reach-v3`` at the model's resolution. A summed shaped reward is a function of every action of its
episode, so equal rewards (exactly, as ``repr``) pin the actions; the serial path also pins how many noise
draws its generator made (its state's digest), the plugin the sha256 of its actions.
"""

from __future__ import annotations

import hashlib
import json
import os
from functools import partial

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

from jopat_rl import JOPATConfig  # noqa: E402
from jopat_rl.envs.metaworld import make_metaworld_env  # noqa: E402
from jopat_rl.evaluation import EpisodeSpec, evaluate, first_episodes  # noqa: E402
from jopat_rl.modules import JOPATWorldModel, make_jopat_policy  # noqa: E402

# (key, success, length, repr(summed reward)): the same for 1 unbatched worker and 2 batched ones
WORKER_EPISODES = [["reach-v3|0|0", False, 12, "16.344630122184753"], ["reach-v3|0|1", False, 5, "8.019078612327576"],
                   ["reach-v3|0|2", False, 10, "18.77613079547882"]]
COLLECTOR_EPISODES = {"flags": [False] * 4, "lengths": [12] * 4,
                      "generator": "c3d21b15f2237bf42c4f9614801c662e7ec6d008935b1931419d454d5cd9754a"}
PAIRED_EPISODES = [{"episode": 0, "success": False, "length": 12}, {"episode": 1, "success": False, "length": 12}]
LEROBOT_ACTIONS = {"sha256": "3275f9ec5a9857772d1a4b728e6de187e6d2d89c74cec9137f37603f86a123a1",
                   "replans": [1, 1, 1, 1, 2, 2, 2, 1, 1, 1, 1]}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return JOPATWorldModel(JOPATConfig.tiny()).eval()


def _factory(model, **kwargs):
    return partial(make_metaworld_env, image_size=model.cfg.image_size, config=model.cfg, **kwargs)


@pytest.mark.parametrize("workers,batched,bare", [(1, False, False), (2, True, False), (2, True, True)])
def test_worker_episodes_are_the_references(model, one_thread, tmp_path, workers, batched, bare):
    """``bare``: the model itself as the policy; the worker path's noise is per episode, whatever the policy's
    own generator."""
    # unequal step limits: one worker starts its next episode while the other is mid-chunk
    specs = [EpisodeSpec("reach-v3", 0, 0, 12), EpisodeSpec("reach-v3", 0, 1, 5), EpisodeSpec("reach-v3", 0, 2, 10)]
    log = tmp_path / "episodes.jsonl"
    evaluate(model if bare else make_jopat_policy(model, seed=0), _factory(model), specs, num_workers=workers, batched=batched,
             results_path=log, progress=False, preload=["jopat_rl.envs.metaworld"])
    recs = sorted((json.loads(line) for line in log.read_text().splitlines()), key=lambda r: r["key"])
    assert [[r["key"], r["success"], r["length"], repr(r["reward"])] for r in recs] == WORKER_EPISODES


def test_collector_episodes_are_the_references(model, one_thread):
    policy = make_jopat_policy(model, seed=0)
    report = evaluate(policy, _factory(model, max_steps=12), episodes=2, seeds=[0, 1], tasks=["reach-v3"],
                      frames_per_batch=12)["reach-v3"]
    state = hashlib.sha256(repr(policy.actor.generator.get_state().tolist()).encode()).hexdigest()
    assert {"flags": list(report.success_flags), "lengths": list(report.lengths), "generator": state} \
        == COLLECTOR_EPISODES


def test_paired_episodes_are_the_references(model, one_thread):
    eps = first_episodes(make_jopat_policy(model, seed=0), _factory(model, max_steps=12), "reach-v3", [0, 1],
                         max_steps=12)
    assert [e.as_dict() for e in eps] == PAIRED_EPISODES


def test_lerobot_select_action_is_the_reference(one_thread):
    pytest.importorskip("lerobot")
    from lerobot.configs.parser import load_plugin
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_policy_config

    load_plugin("jopat_rl.lerobot")
    cam = "observation.images.front"
    cfg = make_policy_config("jopat", device="cpu", overrides={"depth": 1, "executed_prefix": 4},
                             input_features={cam: PolicyFeature(FeatureType.VISUAL, (3, 64, 64))},
                             output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    torch.manual_seed(0)
    policy = get_policy_class("jopat")(cfg).eval()
    frames = torch.Generator().manual_seed(1)
    torch.manual_seed(3)
    actions, replans = [], []
    for t in range(11):
        if t == 7:  # an episode boundary mid-chunk: the next call replans
            policy.reset()
        obs = {cam: torch.rand(2, 3, 64, 64, generator=frames), "task": ["x", "x"]}
        actions.append(policy.select_action(obs))
        replans.append(policy.replans)
    digest = hashlib.sha256(torch.stack(actions).numpy().tobytes()).hexdigest()
    assert {"sha256": digest, "replans": replans} == LEROBOT_ACTIONS

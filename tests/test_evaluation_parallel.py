"""The evaluator over worker processes (jopat_rl.evaluation.evaluate with specs): batched workers give the serial results, a SIGKILLed
run resumes with every episode once, a crashed worker is a recorded fault, and the LIBERO protocol path."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest
import torch

from jopat_rl.envs.metaworld import make_metaworld_env
from jopat_rl.envs.perturbations.faults import SimFault
from jopat_rl.evaluation import EpisodeSpec, episode_specs, evaluate
from jopat_rl.evaluation.episode_log import EpisodeLog
from jopat_rl.experts import make_metaworld_expert

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["reach-v3", "push-v3"]
STATE_ONLY = partial(make_metaworld_env, pixels=False)
FAST = {"progress": False, "preload": ["jopat_rl.envs.metaworld"]}


def _experts():
    return {t: make_metaworld_expert(t) for t in TASKS}


def _outcomes(report) -> dict:
    return {(t.task, i): (f, n) for t in report for i, (f, n) in enumerate(zip(t.success_flags, t.lengths))}


def _records(path, run="default") -> dict:
    return {r["key"]: r for r in EpisodeLog(path, run).read()}


def test_two_batched_workers_give_the_serial_episodes(tmp_path):
    """Same specs: 2 workers with one batched policy call per step == 1 worker with one call per env and step,
    episode by episode (success, length and summed shaped reward, which is a function of the whole trajectory)."""
    specs = episode_specs(TASKS, seeds=[3], episodes=3, max_steps=80)
    serial = evaluate(_experts(), STATE_ONLY, specs, num_workers=1, batched=False,
                      results_path=tmp_path / "serial.jsonl", **FAST)
    parallel = evaluate(_experts(), STATE_ONLY, specs, num_workers=2, batched=True,
                        results_path=tmp_path / "parallel.jsonl", **FAST)
    assert _outcomes(parallel) == _outcomes(serial)
    a, b = _records(tmp_path / "serial.jsonl"), _records(tmp_path / "parallel.jsonl")
    assert sorted(a) == sorted(b) == sorted(s.key for s in specs)
    for k in a:
        assert b[k]["reward"] == pytest.approx(a[k]["reward"], rel=1e-6), k
    assert {r["worker"] for r in b.values()} == {0, 1}  # both workers ran episodes
    assert len({round(r["reward"], 3) for r in a.values()}) == len(a)  # distinct episodes: a real comparison
    assert serial["reach-v3"].successes == 3  # the expert solves reach: episodes end at success, not the limit


@pytest.mark.slow
def test_jopat_policy_batched_parallel_equals_serial_with_per_episode_noise(tmp_path, one_thread):
    """An (untrained) tiny JOPAT policy sampling with noise: per-episode noise streams make its episodes
    independent of batching and worker count; a shared generator would not (it is the control)."""
    from jopat_rl import JOPATConfig
    from jopat_rl.modules import JOPATWorldModel, make_jopat_policy

    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(depth=1, num_inference_steps=2)
    policy = make_jopat_policy(JOPATWorldModel(cfg).eval(), seed=0)
    factory = partial(make_metaworld_env, image_size=cfg.image_size, frame_history=2)
    specs = episode_specs(["reach-v3"], seeds=[0], episodes=3, max_steps=20)  # 20 steps: 3 replans of 8
    runs = {}
    for name, workers, batched in (("serial", 1, False), ("parallel", 2, True)):
        evaluate(policy, factory, specs, num_workers=workers, batched=batched,
                 results_path=tmp_path / f"{name}.jsonl", **FAST)
        runs[name] = _records(tmp_path / f"{name}.jsonl")
    for k, rec in runs["serial"].items():
        assert (runs["parallel"][k]["length"], runs["parallel"][k]["success"]) == (rec["length"], rec["success"])
        assert runs["parallel"][k]["reward"] == pytest.approx(rec["reward"], rel=1e-5), k
    assert len({round(r["reward"], 4) for r in runs["serial"].values()}) == len(specs)
    policy.actor.noise_key = None  # the control: one generator shared by all episodes, drawn in batch order
    for name, workers, batched in (("shared-serial", 1, False), ("shared-parallel", 2, True)):
        evaluate(policy, factory, specs, num_workers=workers, batched=batched,
                 results_path=tmp_path / f"{name}.jsonl", **FAST)
        runs[name] = _records(tmp_path / f"{name}.jsonl")
    assert any(runs["shared-parallel"][k]["reward"] != pytest.approx(r["reward"], rel=1e-5)
               for k, r in runs["shared-serial"].items())


_KILL_SCRIPT = """
import sys
from functools import partial
from jopat_rl.envs.metaworld import make_metaworld_env
from jopat_rl.evaluation import episode_specs, evaluate
from jopat_rl.experts import make_metaworld_expert
specs = episode_specs(["push-v3"], seeds=[5], episodes=int(sys.argv[2]), max_steps=120)
evaluate({"push-v3": make_metaworld_expert("push-v3")}, partial(make_metaworld_env, pixels=False), specs,
         num_workers=1, results_path=sys.argv[1], run_id="kill-test", progress=False)
"""


def test_sigkill_mid_evaluation_resumes_with_every_episode_once(tmp_path):
    """SIGKILL the evaluating process group after its first recorded episodes; the rerun skips those and
    finishes; the log holds each episode exactly once and the totals equal an uninterrupted run's."""
    n = 8
    log = tmp_path / "episodes.jsonl"
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL="egl")
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(log), str(n)], env=env, cwd=ROOT,
                            start_new_session=True, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and log.read_text().count("\n") >= 2:
            break
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the evaluation and its worker processes, like kill -9 of the job
    proc.wait()
    before = len(EpisodeLog(log, "kill-test").read())
    assert 2 <= before < n, f"the kill should land mid-way, found {before} of {n} episodes recorded"
    specs = episode_specs(["push-v3"], seeds=[5], episodes=n, max_steps=120)
    experts = {"push-v3": make_metaworld_expert("push-v3")}
    resumed = evaluate(experts, STATE_ONLY, specs, num_workers=1, results_path=log, run_id="kill-test", **FAST)
    keys = [json.loads(line)["key"] for line in log.read_text().splitlines() if line.strip().endswith("}")]
    assert sorted(keys) == sorted(s.key for s in specs)  # every episode exactly once
    reference = evaluate(experts, STATE_ONLY, specs, num_workers=1, **FAST)
    assert _outcomes(resumed) == _outcomes(reference)
    assert resumed["push-v3"].successes == reference["push-v3"].successes


def test_a_crashing_worker_is_a_recorded_fault_and_the_evaluation_completes(tmp_path):
    """The env segfaults (SIGSEGV in the worker process) at step 3 of the second episode each env instance runs:
    those episodes are faults (counted apart in the table), their worker is replaced, and every other episode
    gives what a fault-free run gives."""
    crashing = partial(make_metaworld_env, pixels=False,
                       perturbations=[SimFault(kind="segfault", at_step=3, episodes=(1,))])
    specs = episode_specs(["reach-v3"], seeds=[2], episodes=5, max_steps=80)
    experts = {"reach-v3": make_metaworld_expert("reach-v3")}
    report = evaluate(experts, crashing, specs, num_workers=2, results_path=tmp_path / "e.jsonl", **FAST)
    recs = _records(tmp_path / "e.jsonl")
    faults = {k: r for k, r in recs.items() if r["fault"]}
    assert sorted(recs) == sorted(s.key for s in specs)
    assert faults and len(faults) < len(specs)
    assert all("worker process died (exit code -11)" in r["fault"] and r["length"] == 2 for r in faults.values())
    result = report["reach-v3"]
    assert result.num_faults == len(faults) and result.episodes == len(specs)
    assert "| Faults |" in report.table() and f"| {len(faults)} |" in report.table()
    clean = _records_of(evaluate(experts, STATE_ONLY, specs, num_workers=1, **FAST), specs)
    for k, r in recs.items():
        if not r["fault"]:
            assert (r["success"], r["length"]) == clean[k]
    # a fault is a failed episode, counted apart; the others count as in the fault-free run
    assert result.successes == sum(clean[k][0] for k in recs if k not in faults)


def _records_of(report, specs) -> dict:
    out = {}
    for t in report:
        for s, f, n in zip([s for s in specs if s.task == t.task], t.success_flags, t.lengths):
            out[s.key] = (f, n)
    return out


def test_bad_specs_and_a_failing_factory_are_named(tmp_path):
    spec = EpisodeSpec("reach-v3", 0, 0, 10)
    with pytest.raises(ValueError, match="unique"):
        evaluate(_experts(), STATE_ONLY, [spec, spec], **FAST)
    with pytest.raises(RuntimeError, match="env_factory failed for task 'no-such-task-v3'"):
        evaluate({"no-such-task-v3": make_metaworld_expert("reach-v3")}, STATE_ONLY,
                 [EpisodeSpec("no-such-task-v3", 0, 0, 10)], **FAST)
    with pytest.raises(TypeError, match=r"options \['episodes'\] do not apply .* leave specs out"):
        evaluate(_experts(), STATE_ONLY, [spec], episodes=3, **FAST)
    with pytest.raises(TypeError, match=r"options \['results_path'\] do not apply without specs"):
        evaluate(_experts(), STATE_ONLY, episodes=1, results_path=tmp_path / "e.jsonl")
    with pytest.raises(ValueError, match="num_workers=2: the collector protocol"):
        evaluate(_experts(), STATE_ONLY, episodes=1, num_workers=2)


@pytest.mark.slow
def test_libero_protocol_through_the_parallel_evaluator_writes_table1(tmp_path, one_thread):
    """libero_spatial task 0, init states 0 and 1, 2 workers, a tiny task-conditioned JOPAT checkpoint: the
    recipe runs the protocol (suite step limit 220, 10 settle steps, fixed seed) and writes the Table 1 row."""
    pytest.importorskip("libero")
    from jopat_rl import JOPATConfig
    from jopat_rl.envs.libero import LIBERO_MAX_STEPS, SETTLE_STEPS, libero_instruction
    from jopat_rl.modules import JOPATWorldModel
    from recipes.evaluate import utils

    names = (libero_instruction("libero_spatial", 0), libero_instruction("libero_spatial", 1))
    cfg = JOPATConfig.tiny(depth=1, image_size=32, action_dim=7, state_dim=9, num_inference_steps=2,
                           task_conditioning="embedding", task_names=names)
    ckpt = tmp_path / "model_ema.pt"
    JOPATWorldModel(cfg).save(ckpt)
    env = utils.LiberoFactory(cfg, None)(task="libero_spatial:0", seed=0)
    base = env.base_env
    assert (base.settle_steps, base.max_episode_steps) == (SETTLE_STEPS, LIBERO_MAX_STEPS["libero_spatial"]) \
        == (10, 220)
    assert env.reset()["pixels"].shape[-2:] == (32, 32) and int(env.reset()["task_index"]) == 0
    env.close()
    out = subprocess.run(
        [sys.executable, "-m", "recipes.evaluate.main", "--config-name=libero", f"checkpoint={ckpt}",
         f"run_dir={tmp_path / 'run'}", "device=cpu", "env.tasks=[libero_spatial:0]", "eval.episodes=2",
         "eval.num_workers=2"], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL="egl"),
        capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stderr[-3000:]
    table = (tmp_path / "run" / "success_table.md").read_text()
    assert "| Method | Spatial SR | Object SR | Goal SR | Long SR | Average SR |" in table
    recs = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["episode"] for r in recs) == [0, 1] and {r["task"] for r in recs} == {"libero_spatial:0"}
    assert all(r["success"] or r["length"] == 220 for r in recs)  # a failure runs the suite's full limit


def test_episode_log_examples():
    import doctest

    from jopat_rl.evaluation import episode_log

    res = doctest.testmod(episode_log)
    assert res.attempted > 0 and res.failed == 0


def test_run_identity_is_the_evaluated_weights_for_a_file_or_a_model_directory(tmp_path):
    """The episode log's run id comes from the loaded weights, so a ``save_pretrained`` directory (which a
    file hash cannot read) and the same weights as a ``save`` file share it, and other weights do not."""
    from omegaconf import OmegaConf

    from jopat_rl import JOPATConfig
    from jopat_rl.modules import JOPATWorldModel
    from recipes.evaluate.utils import run_identity

    model = JOPATWorldModel(JOPATConfig.tiny(depth=1))
    model.save_pretrained(tmp_path / "model_ema")
    model.save(tmp_path / "model_ema.pt")
    cfg = OmegaConf.load("recipes/evaluate/config.yaml")
    ids = {}
    for name in ("model_ema", "model_ema.pt"):
        cfg.checkpoint = str(tmp_path / name)
        ids[name] = run_identity(cfg, JOPATWorldModel.load(tmp_path / name))
    assert ids["model_ema"] == ids["model_ema.pt"]
    with torch.no_grad():
        model.action_head.bias.add_(1.0)
    assert run_identity(cfg, model) != ids["model_ema.pt"]
    cfg.env.max_steps = 77  # a setting that changes the episodes
    assert run_identity(cfg, JOPATWorldModel.load(tmp_path / "model_ema.pt")) != ids["model_ema.pt"]


def test_the_evaluate_recipe_expert_baseline_plays_the_policy_s_own_layouts():
    """``recipes.evaluate`` pairs its scripted-expert row with JOPAT: the expert's state-only env and JOPAT's pixel
    env (``make_eval_env_factory``) start every spec from the same layout, and the expert plays exactly those
    specs. Control: another spec is another layout, so equal states are not a property of every reset."""
    from jopat_rl import JOPATConfig
    from jopat_rl.evaluation import seed_episode
    from recipes.common import builders

    specs = episode_specs(["reach-v3"], seeds=[100], episodes=2, max_steps=30)
    pixel_env = builders.make_eval_env_factory(JOPATConfig.tiny(action_dim=4), "corner", 30)
    starts = []
    for spec in specs:
        states = []
        for env in (pixel_env(task=spec.task, seed=spec.seed), STATE_ONLY("reach-v3", seed=spec.seed, max_steps=30)):
            seed_episode(env, spec)
            states.append(env.reset()["state"])
            env.close()
        assert torch.equal(states[0], states[1]), spec.key
        starts.append(states[0])
    assert not torch.equal(starts[0], starts[1])

    expert, rnd = builders.evaluate_baselines("reach-v3", [100], 2, 30, specs=specs)
    alone = evaluate(_experts(), STATE_ONLY, specs, **FAST)["reach-v3"]
    assert expert.episodes == 2 and (expert.success_flags, expert.lengths) == (alone.success_flags, alone.lengths)
    assert rnd.episodes == 2

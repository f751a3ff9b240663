"""Simulator faults: a step that raises or goes numerically unstable ends that episode as a failure,
the reason is recorded, and the evaluation continues (jopat_rl.envs.fault_guard.FaultGuard)."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from functools import partial  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from jopat_rl.envs.fault_guard import FAULT_CODE, FaultGuard  # noqa: E402
from jopat_rl.envs.metaworld import make_metaworld_env  # noqa: E402
from jopat_rl.envs.perturbations import InjectedSimFault, SimFault  # noqa: E402
from jopat_rl.evaluation import evaluate  # noqa: E402
from jopat_rl.experts import make_metaworld_expert  # noqa: E402


class CountingEnv(EnvBase):
    """Succeeds at step 3; episode ``bad_episode`` misbehaves at step 2 (``mode``: raise / nan)."""

    def __init__(self, mode="nan", bad_episode=0, seed=0):
        super().__init__(batch_size=torch.Size([]))
        self.mode, self.bad_episode, self.episode, self.t = mode, bad_episode, -1, 0
        flag = Categorical(2, shape=(1,), dtype=torch.bool)
        self.observation_spec = Composite(state=Unbounded(shape=(2,)), success=flag.clone())
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, td=None, **kw):
        self.episode, self.t = self.episode + 1, 0
        return TensorDict(state=torch.zeros(2), success=torch.zeros(1, dtype=torch.bool),
                          done=torch.zeros(1, dtype=torch.bool), terminated=torch.zeros(1, dtype=torch.bool))

    def _step(self, td):
        self.t += 1
        if self.episode == self.bad_episode and self.t == 2:
            if self.mode == "raise":
                raise RuntimeError("solver diverged")
            state = torch.tensor([float("nan"), 1.0])
        else:
            state = torch.full((2,), float(self.t))
        ok = torch.tensor([self.t >= 3])
        return TensorDict(state=state, success=ok, reward=ok.float(), done=ok.clone(), terminated=ok.clone())

    def _set_seed(self, seed):
        pass


def test_guard_nan_state_ends_episode_and_never_leaks_nan():
    env = FaultGuard(CountingEnv("nan", bad_episode=0))
    td = env.rollout(10, break_when_any_done=False)
    assert torch.isfinite(td["next", "state"]).all(), "the policy must never see the NaN state"
    first = td["next", "done"].reshape(-1).nonzero()[0].item()
    assert first == 1 and not td["next", "success"][first] and td["next", FAULT_CODE][first].item() == 2
    assert env.faults == [{"episode": 0, "step": 2, "code": 2, "reason": "non-finite values in ['state']"}]
    assert td["next", "success"][first + 3].item(), "the next episode runs normally"


@pytest.mark.parametrize("mode,code", [("raise", 1), ("nan", 2)])
def test_evaluate_continues_after_fault(mode, code):
    report = evaluate("random", lambda seed: CountingEnv(mode, bad_episode=1), episodes=4, seeds=[0, 1])
    r = report["env"]
    assert r.episodes == 8 and r.successes == 6, r
    assert r.success_flags[:4] == [True, False, True, True]
    assert len(r.faults) == 2 and r.faults[0].startswith("episode 1 (seed 0):")
    assert ("solver diverged" if mode == "raise" else "non-finite") in r.faults[0]
    assert "Faults |" in report.table() and report.table().splitlines()[-1].endswith(" 2 |")
    # batched envs (SerialEnv of guarded envs): counted the same, reason from the fault code
    r2 = evaluate("random", lambda seed: CountingEnv(mode, bad_episode=1), episodes=4, seeds=[0], num_envs=2,
                  parallel=False)["env"]
    assert r2.episodes == 4 and len(r2.faults) >= 1 and r2.successes == 4 - len(r2.faults)


def test_without_guard_the_error_propagates():
    with pytest.raises(RuntimeError, match="solver diverged"):
        evaluate("random", lambda seed: CountingEnv("raise", bad_episode=0), episodes=2, fault_tolerant=False)


def test_metaworld_exception_and_mujoco_instability_are_failures_not_crashes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to ./MUJOCO_LOG.TXT
    expert = {"reach-v3": make_metaworld_expert("reach-v3")}
    raising = partial(make_metaworld_env, pixels=False,
                      perturbations=[SimFault(kind="raise", at_step=5, episodes=(1,))])
    r = evaluate(expert, raising, episodes=3, seeds=[0])["reach-v3"]
    assert r.success_flags == [True, False, True] and r.lengths[1] == 5
    assert len(r.faults) == 1 and "InjectedSimFault" in r.faults[0] and "episode 1 (seed 0)" in r.faults[0]
    # NaN qpos: MuJoCo prints a warning and silently resets the state; the guard catches the warning
    unstable = partial(make_metaworld_env, pixels=False, perturbations=[SimFault(kind="nan", at_step=4, episodes=(0,))])
    r = evaluate(expert, unstable, episodes=2, seeds=[0])["reach-v3"]
    assert r.success_flags == [False, True] and r.lengths[0] == 4
    assert "mjWARN_BADQPOS" in r.faults[0]
    with pytest.raises(InjectedSimFault):
        evaluate(expert, raising, episodes=2, seeds=[0], fault_tolerant=False)

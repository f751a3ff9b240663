"""FaultGuard: a simulator fault ends the episode as a failure instead of crashing the run."""

from __future__ import annotations

import logging

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase

from jopat_rl.keys import SUCCESS

__all__ = ["FaultGuard", "FAULT_CODE", "FAULT_REASONS"]

log = logging.getLogger(__name__)

FAULT_CODE = "fault_code"  # int64 [1] in every step of a FaultGuard env: 0 = ok, else FAULT_REASONS
FAULT_REASONS = {1: "exception in step", 2: "non-finite values", 3: "MuJoCo warning (unstable simulation)"}


class FaultGuard(EnvBase):
    """Ends an episode as a failure, instead of crashing the run, when the simulator faults.

    Wraps one unbatched env. A step that raises, returns NaN/inf in any float entry (state,
    qpos, reward, ...), or makes MuJoCo count a new warning (``mjData.warning``: bad
    qpos/qvel/qacc, i.e. the simulation went unstable and MuJoCo silently reset it) is replaced
    by the last good observation with ``terminated = done = True``, ``success = False``,
    ``reward = 0`` and ``fault_code`` set (:data:`FAULT_REASONS`). The reason, episode and step go
    to :attr:`faults` and the log; the next ``reset`` starts a fresh episode, so an evaluation
    continues. MuJoCo warnings are read from the first ``mj_data`` found on the env or its
    ``base_env``. Exceptions in ``reset`` are not absorbed (there is no observation to return).
    """

    def __init__(self, env: EnvBase, check_warnings: bool = True):
        if env.batch_size != torch.Size([]):
            raise ValueError(f"FaultGuard wraps one unbatched env, got batch_size={tuple(env.batch_size)}")
        super().__init__(device=env.device, batch_size=env.batch_size)
        self.env = env
        self.full_observation_spec = env.full_observation_spec.clone()
        self.full_action_spec = env.full_action_spec.clone()
        self.full_reward_spec = env.full_reward_spec.clone()
        self.full_done_spec = env.full_done_spec.clone()
        self.full_state_spec = env.full_state_spec.clone()
        self.observation_spec[FAULT_CODE] = Categorical(len(FAULT_REASONS) + 1, shape=(1,), dtype=torch.int64,
                                                        device=env.device)
        self.check_warnings = check_warnings
        self.faults: list[dict] = []
        self._last: TensorDictBase | None = None
        self._episode = -1
        self._t = 0

    def _mj_data(self):
        e = self.env
        for _ in range(8):
            d = getattr(e, "mj_data", None)
            if d is not None:
                return d
            e = getattr(e, "base_env", None)
            if e is None:
                return None
        return None

    def _warning_counts(self):
        d = self._mj_data() if self.check_warnings else None
        return None if d is None else [int(w.number) for w in d.warning]

    def _with_code(self, td: TensorDictBase, code: int) -> TensorDictBase:
        td.set(FAULT_CODE, torch.full((1,), code, dtype=torch.int64, device=self.device))
        return td

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = self.env.reset(**kwargs)
        self._episode += 1
        self._t = 0
        self._last = out.exclude(*[k for k in out.keys() if k in self.full_done_spec.keys()]).clone()
        return self._with_code(out, 0)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._t += 1
        before = self._warning_counts()
        code, reason, out = 0, "", None
        try:
            out = self.env.step(tensordict.copy()).get("next")
        except Exception as err:  # noqa: BLE001 - any simulator error ends the episode, not the run
            code, reason = 1, f"{type(err).__name__}: {err}"
        if out is not None:
            bad = [str(k) for k, v in out.items(True, True)
                   if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all()]
            after = self._warning_counts()
            if bad:
                code, reason = 2, f"non-finite values in {bad}"
            elif before is not None and after is not None and any(a > b for a, b in zip(after, before)):
                import mujoco

                names = [mujoco.mjtWarning(i).name for i, (a, b) in enumerate(zip(after, before)) if a > b]
                code, reason = 3, f"MuJoCo warning {names}"
        if code == 0:
            self._last = out.exclude(*[k for k in out.keys() if k in self.full_done_spec.keys()
                                       or k in self.full_reward_spec.keys()]).clone()
            return self._with_code(out, 0)
        self.faults.append({"episode": self._episode, "step": self._t, "code": code, "reason": reason})
        log.warning("simulator fault in episode %d at step %d (%s); the episode ends as a failure",
                    self._episode, self._t, reason)
        fail = self._last.clone()
        fail.update(self.full_reward_spec.zero())
        for key in self.full_done_spec.keys(True, True):
            flag = key[-1] if isinstance(key, tuple) else key
            fail.set(key, torch.full(self.full_done_spec[key].shape, flag in ("done", "terminated"),
                                     dtype=torch.bool, device=self.device))
        if SUCCESS in fail.keys():
            fail.set(SUCCESS, torch.zeros_like(fail.get(SUCCESS)))
        return self._with_code(fail, code)

    def _set_seed(self, seed: int | None) -> None:
        self.env.set_seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if not self.env.is_closed:
            self.env.close()
        super().close(raise_if_closed=raise_if_closed)

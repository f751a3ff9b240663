"""The policy side of :func:`~jopat_rl.evaluation.evaluate`: one action per env slot that steps now.

The evaluator serves its worker processes as their replies arrive, so the slots that need an action at one
moment are any subset of the envs, each at its own step of its own episode:

* a chunk policy (``make_jopat_policy``'s receding-horizon wrapper, or a bare ``JOPATActor``) runs through
  torchrl's ``MultiStepActorWrapper``, the same executor the TorchRL policy and the LeRobot plugin use. Each
  slot carries the wrapper's state (its replanning counter and cached chunk) between calls; the ready slots'
  states are stacked, the wrapper replans only the rows whose chunk is spent (one batched model call for
  them) and the others read their next cached action. So each env replans every ``replan_interval``
  (``cfg.executed_prefix``) of its own steps, whatever the other envs do: never in lockstep.
* any other TensorDict policy (the scripted experts; a mapping ``task -> policy``) is called on the ready
  slots of each task at once.

The sampling noise of a JOPAT actor comes from one generator per episode, seeded by the episode's identity
(:attr:`~jopat_rl.evaluation.episodes.EpisodeSpec.noise_seed`) and handed to the actor as its ``noise_key``
entry (:class:`_EpisodeNoise`), so an episode's actions do not depend on which rows it was batched with.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from jopat_rl.keys import ACTION

__all__ = ["PolicyRunner"]

_SLOT = "_eval_slot"  # the row's slot, through which _EpisodeNoise finds the row's episode generator


class _EpisodeNoise(TensorDictModuleBase):
    """Sets each row's DDIM start noise from its own episode's generator, then calls the JOPAT actor.

    Ours because the noise must follow the episode, not the batch: torchrl's wrapper calls the actor on the
    rows that replan now, and a single generator would hand each row a draw that depends on the others."""

    def __init__(self, actor, generators: dict):
        super().__init__()
        self.actor, self.generators = actor, generators
        self.in_keys = [*actor.in_keys, _SLOT]
        self.out_keys = list(actor.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from jopat_rl.devices import module_device

        model = self.actor.world_model
        device = module_device(model)
        gens = [self.generators[int(i)] for i in tensordict.get(_SLOT).reshape(-1).tolist()]
        noise = {m: torch.cat([torch.randn(shape, generator=g, device=device) for g in gens])
                 for m, shape in model.sample_shapes(1).items()}
        tensordict.set(self.actor.noise_key, TensorDict(noise, batch_size=[len(gens)]))
        return self.actor(tensordict)


def _chunk_executor(policy, generators: dict) -> MultiStepActorWrapper | None:
    """torchrl's receding-horizon wrapper over ``policy``'s actor (with per-episode noise when the actor reads
    its noise from the input), or None when ``policy`` does not plan chunks."""
    if isinstance(policy, MultiStepActorWrapper):
        actor, settings = policy.actor, {"n_steps": policy.n_steps, "action_keys": policy.action_keys,
                                         "chunk_keys": policy.chunk_keys, "init_key": policy.init_key,
                                         "replan_interval": policy.replan_interval or policy.n_steps}
    elif policy is not None and hasattr(policy, "action_chunk_key") and hasattr(policy, "world_model"):
        cfg = policy.world_model.cfg
        actor, settings = policy, {"n_steps": cfg.action_horizon, "action_keys": [ACTION],
                                   "chunk_keys": [policy.action_chunk_key], "replan_interval": cfg.executed_prefix}
    else:
        return None
    if getattr(actor, "world_model", None) is not None and getattr(actor, "noise_key", None) is not None:
        actor = _EpisodeNoise(actor, generators)
    return MultiStepActorWrapper(actor, **settings)


class PolicyRunner:
    """Turns the observations of the slots that step now into one action each (module docstring).

    A slot is any object with ``obs`` (the worker's packed observation), ``spec`` (its
    :class:`~jopat_rl.evaluation.episodes.EpisodeSpec`), ``index`` (unique per slot) and ``carry`` (the chunk
    executor's state, set here)."""

    def __init__(self, policy, batched: bool):
        self.batched = batched
        self.policies = dict(policy) if isinstance(policy, Mapping) else None
        single = None if self.policies is not None else policy
        if isinstance(single, str):
            raise ValueError(f"policy {single!r}: the worker evaluator takes a TensorDict policy (the random "
                             f"baseline runs through jopat_rl.evaluation.evaluate without specs)")
        self.single = single
        self.generators: dict = {}
        self.executor = _chunk_executor(single, self.generators)
        actor = self.executor.actor if self.executor is not None else None
        mods = [actor] if actor is not None else list((self.policies or {None: single}).values())
        skip = (getattr(single, "init_key", None), _SLOT)
        self.in_keys = list(dict.fromkeys(k for m in mods for k in getattr(m, "in_keys", []) if k not in skip))
        self.noisy = isinstance(actor, _EpisodeNoise)

    def start_episode(self, slot) -> None:
        slot.carry = None
        if self.noisy:
            from jopat_rl.devices import make_generator, module_device

            model = self.executor.actor.actor.world_model
            self.generators[slot.index] = make_generator(module_device(model), slot.spec.noise_seed)

    def _batch(self, slots) -> TensorDict:
        data = {k: torch.from_numpy(np.stack([s.obs[k] for s in slots])) for k in self.in_keys if k in slots[0].obs}
        return TensorDict(data, batch_size=[len(slots)])

    def _groups(self, slots) -> list:
        return [slots] if self.batched else [[s] for s in slots]

    def _chunk_actions(self, slots) -> list[np.ndarray]:
        ex = self.executor
        out = []
        for group in self._groups(slots):
            td = self._batch(group)
            inputs = set(td.keys())
            td.set(_SLOT, torch.tensor([s.index for s in group]))
            td.set(ex.init_key, torch.tensor([[s.carry is None] for s in group]))
            carried = [s.carry for s in group]
            if any(c is not None for c in carried):  # a fresh row gets a zero cache: is_init replaces it
                blank = next(c for c in carried if c is not None).clone().zero_()
                td.update(torch.stack([c if c is not None else blank for c in carried]))
            with torch.no_grad():
                td = ex(td)
            state = td.exclude(*inputs, _SLOT, ex.init_key, *getattr(ex.actor, "in_keys", []))
            for s, row in zip(group, state.unbind(0)):
                s.carry = row.exclude(*ex.action_keys)
            out += list(td.get(ex.action_keys[0]).detach().cpu().numpy())
        return out

    def _call(self, module, slots, key) -> list[np.ndarray]:
        outs = []
        for group in self._groups(slots):
            with torch.no_grad():
                outs.append(module(self._batch(group)).get(key).detach().cpu())
        return list(torch.cat(outs).numpy())

    def actions(self, slots: list) -> list[np.ndarray]:
        if not slots:
            return []
        if self.executor is not None:
            return self._chunk_actions(slots)
        out: dict[int, np.ndarray] = {}
        by_task: dict = {}
        for i, s in enumerate(slots):
            by_task.setdefault(s.spec.task, []).append(i)
        for task, rows in by_task.items():
            if self.policies is not None:
                if task not in self.policies:
                    raise KeyError(f"no policy for task {task!r}; the policy mapping has {list(self.policies)}")
                module = self.policies[task]
            else:
                module = self.single
            acts = self._call(module, [slots[i] for i in rows], getattr(module, "out_keys", [ACTION])[0])
            for i, a in zip(rows, acts):
                out[i] = a
        return [out[i] for i in range(len(slots))]

"""The naive sampling baseline of ``bench_sampling.py`` and ``tests/test_fast_sampling.py``.

:class:`ReferenceSampler` samples a :class:`~jopat_rl.modules.JOPATWorldModel` the way the
reference UWM code samples: same architecture and weights, eager under ``torch.no_grad``, the
observation encoded once per chunk *before* the loop (UWM's ``sample`` also encodes once, then
loops), the full ``JOPATWorldModel.denoise`` at every step (timestep MLPs, ``cond_proj`` over
``[c_t, emb...]``, per-block AdaLN, tokenisers, all heads including visibility), and each
modality advanced by diffusers' ``DDIMScheduler.step`` (one scheduler per clipping setting,
``set_timesteps`` at every chunk). No fusion, no caching, no compilation.

It is a benchmark and test fixture, not part of the library: import it with the repository root
on ``sys.path`` (``PYTHONPATH=.``, or pytest's ``pythonpath``) as
``from benchmarks.reference_sampler import ReferenceSampler``.
"""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler


class ReferenceSampler:
    """``sample`` / ``predict`` with the contract of :class:`JOPATWorldModel`, the naive way."""

    def __init__(self, model):
        self.model = model
        s = model.sampler

        def make(clip, prediction_type):
            return DDIMScheduler(
                num_train_timesteps=s.num_train_timesteps,
                beta_schedule="squaredcos_cap_v2",
                clip_sample=clip is not None,
                clip_sample_range=1.0 if clip is None else float(clip),
                set_alpha_to_one=True,
                steps_offset=0,
                prediction_type=prediction_type,
                timestep_spacing="leading",
            )

        self.schedulers = {m: make(s.clip_sample.get(m), s.prediction_type_of(m)) for m in model.modalities}

    @torch.no_grad()
    def sample(self, cond, fixed=None, noise=None, generator=None) -> dict[str, torch.Tensor]:
        model = self.model
        fixed = model.check_fixed(fixed)
        if noise is None:
            noise = model.initial_noise(cond, fixed, generator)
        x = dict(noise)
        b = cond.shape[0]
        zeros = torch.zeros(b, dtype=torch.long, device=cond.device)
        for sch in self.schedulers.values():
            sch.set_timesteps(model.sampler.num_inference_steps, device=cond.device)
        timesteps = next(iter(self.schedulers.values())).timesteps
        out = {}
        for t in timesteps:
            ts = {m: t.expand(b).to(cond.device) for m in x}
            ts.update({m: zeros for m in fixed})
            out = model.denoise({**x, **fixed}, ts, cond)
            x = {m: self.schedulers[m].step(out[m], t, v, eta=0.0).prev_sample for m, v in x.items()}
        extra = {k: v for k, v in out.items() if k not in x and k not in fixed}
        return {**x, **fixed, **extra}

    @torch.no_grad()
    def predict(self, pixels_history, state=None, task_index=None, generator=None, fixed_action=None):
        model = self.model
        cond = model.encode_observation(pixels_history, state, task_index)
        fixed = None if fixed_action is None else {"action": model.action_norm.normalize(fixed_action)}
        out = self.sample(cond, fixed=fixed, generator=generator)
        out["action"] = model.action_norm.denormalize(out["action"])
        if "track" in out:
            out["track"] = model.denormalize_tracks(out["track"])
        return out


__all__ = ["ReferenceSampler"]

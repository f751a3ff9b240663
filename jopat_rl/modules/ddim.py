"""DDIM noise schedule and deterministic sampler in plain tensor ops.

It reproduces diffusers' ``DDIMScheduler`` (``beta_schedule="squaredcos_cap_v2"``,
``timestep_spacing="leading"``, ``set_alpha_to_one=True``, ``steps_offset=0``, ``eta=0``,
epsilon prediction); ``tests/test_ddim.py`` checks it against diffusers within 1e-5.

It is our own code rather than a wrapper around diffusers for two JOPAT-specific reasons:

* several modalities are denoised in one loop, each with its own timestep, and any of them
  can be *held fixed* at given clean values (timestep 0), which turns the same network into a
  policy, a forward-dynamics model (tracks and latents given actions) or a video model;
* the loop uses only tensor indexing and arithmetic (no ``.item()``, no Python-side
  scheduler state), so it can be ``torch.compile``-d or CUDA-graph captured.

Examples:
    >>> import torch
    >>> from jopat_rl.modules import DDIMSampler
    >>> sampler = DDIMSampler(num_train_timesteps=100, num_inference_steps=10)
    >>> sampler.inference_timesteps.tolist()
    [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    >>> out = sampler.sample(lambda x, t: {k: torch.zeros_like(v) for k, v in x.items()},
    ...                      noise={"action": torch.randn(2, 19, 7)})
    >>> out["action"].shape
    torch.Size([2, 19, 7])
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import torch
from torch import nn


def squaredcos_cap_v2_betas(num_train_timesteps: int, max_beta: float = 0.999) -> torch.Tensor:
    """The cosine schedule of Nichol & Dhariwal (2021), as diffusers' ``squaredcos_cap_v2``."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1 - alpha_bar((i + 1) / num_train_timesteps) / alpha_bar(i / num_train_timesteps), max_beta)
        for i in range(num_train_timesteps)
    ]
    return torch.tensor(betas, dtype=torch.float32)


class DDIMSampler(nn.Module):
    """Multi-modality DDIM (eta=0) over a dict of tensors.

    Args:
        num_train_timesteps: length of the training noise schedule (paper: 100).
        num_inference_steps: denoising steps at sampling time (paper: 10).
        clip_sample: per-modality clamp of the predicted clean sample, e.g. ``{"action": 1.0}``;
            modalities not listed are not clipped (as diffusers with ``clip_sample=False``).
    """

    def __init__(
        self,
        num_train_timesteps: int = 100,
        num_inference_steps: int = 10,
        clip_sample: Mapping[str, float | None] | None = None,
    ):
        super().__init__()
        if not 1 <= num_inference_steps <= num_train_timesteps:
            raise ValueError(
                f"num_inference_steps={num_inference_steps} must lie in [1, num_train_timesteps={num_train_timesteps}]"
            )
        self.num_train_timesteps = num_train_timesteps
        self.num_inference_steps = num_inference_steps
        self.clip_sample = {k: v for k, v in (clip_sample or {}).items() if v is not None}
        betas = squaredcos_cap_v2_betas(num_train_timesteps)
        alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)
        self.register_buffer("betas", betas, persistent=False)
        self.register_buffer("alphas_cumprod", alphas_cumprod, persistent=False)
        # "leading" spacing: [90, 80, ..., 0] for 100/10.
        ratio = num_train_timesteps // num_inference_steps
        timesteps = torch.arange(num_inference_steps - 1, -1, -1, dtype=torch.long) * ratio
        prev = timesteps - ratio
        # alpha of the previous step; the final step goes to alpha=1 (set_alpha_to_one).
        alpha_prev = torch.where(prev >= 0, alphas_cumprod[prev.clamp(min=0)], torch.ones(()))
        self.register_buffer("inference_timesteps", timesteps, persistent=False)
        self.register_buffer("_alpha_t", alphas_cumprod[timesteps], persistent=False)
        self.register_buffer("_alpha_prev", alpha_prev, persistent=False)

    # --- training side -------------------------------------------------------------------
    def sample_timesteps(self, batch_size: int, device=None, generator=None) -> torch.Tensor:
        """Uniform integer timesteps in ``[0, num_train_timesteps)``."""
        return torch.randint(0, self.num_train_timesteps, (batch_size,), device=device, generator=generator)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """``sqrt(abar_t) x0 + sqrt(1 - abar_t) eps`` with one timestep per batch element."""
        a = self.alphas_cumprod[timesteps].to(x0.dtype)
        a = a.reshape(a.shape + (1,) * (x0.ndim - a.ndim))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    # --- sampling side --------------------------------------------------------------------
    def step(
        self,
        x_t: torch.Tensor,
        eps: torch.Tensor,
        alpha_t: torch.Tensor,
        alpha_prev: torch.Tensor,
        clip: float | None = None,
    ) -> torch.Tensor:
        """One deterministic DDIM update (eta=0) given the cumulative alphas of both ends."""
        x0 = (x_t - (1 - alpha_t).sqrt() * eps) / alpha_t.sqrt()
        if clip is not None:
            x0 = x0.clamp(-clip, clip)
        return alpha_prev.sqrt() * x0 + (1 - alpha_prev).sqrt() * eps

    def sample(
        self,
        denoise_fn: Callable[[dict[str, torch.Tensor], dict[str, torch.Tensor]], Mapping[str, torch.Tensor]],
        noise: Mapping[str, torch.Tensor],
        fixed: Mapping[str, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Denoise every modality in ``noise`` jointly; hold those in ``fixed`` at their values.

        Args:
            denoise_fn: ``(x, timesteps) -> eps`` where ``x`` and ``timesteps`` are dicts keyed by
                modality (timesteps are ``long [B]``) and ``eps`` holds a prediction per sampled
                modality. Extra outputs (e.g. visibility logits) are returned from the last call
                under their own keys.
            noise: the initial Gaussian sample of each modality to generate.
            fixed: clean values of conditioning modalities; they enter every call at timestep 0.

        Returns:
            dict with the final sample of each generated modality, the fixed values, and the
            extra outputs of the last ``denoise_fn`` call.
        """
        fixed = dict(fixed or {})
        overlap = set(fixed) & set(noise)
        if overlap:
            raise ValueError(f"modalities {sorted(overlap)} are both sampled and fixed")
        if not noise:
            raise ValueError("nothing to sample: `noise` is empty")
        x = dict(noise)
        ref = next(iter(noise.values()))
        batch = ref.shape[0]
        zeros = torch.zeros(batch, dtype=torch.long, device=ref.device)
        extra: dict[str, torch.Tensor] = {}
        for i in range(self.num_inference_steps):
            t = self.inference_timesteps[i].expand(batch)
            timesteps = {k: t for k in x}
            timesteps.update({k: zeros for k in fixed})
            out = denoise_fn({**x, **fixed}, timesteps)
            a_t, a_prev = self._alpha_t[i], self._alpha_prev[i]
            x = {k: self.step(v, out[k], a_t, a_prev, self.clip_sample.get(k)) for k, v in x.items()}
            extra = {k: v for k, v in out.items() if k not in x and k not in fixed}
        return {**x, **fixed, **extra}


__all__ = ["DDIMSampler", "squaredcos_cap_v2_betas"]

"""JointDiT: the shared DiT-style denoiser over ``[action, visual latent, track, registers]``.

As in UWM, the token sequence is built in one place (:meth:`JointDiT.forward`,
``torch.cat``) and sliced back by named index ranges (:attr:`JointDiT.slices`). What JOPAT
adds is the third modality and its own diffusion timestep: the conditioning vector of every
block is a projection of ``[c_t, emb(tau_a), emb(tau_o), emb(tau_p)]`` (only the modalities
the variant has). AdaLN-Zero modulation and the final layer are zero-initialised, so a fresh
model predicts zero noise and starts as the identity residual stack.

Attention is bidirectional over the whole sequence through
``torch.nn.functional.scaled_dot_product_attention``. An optional per-token ``keep`` mask
removes tokens as attention keys; JOPAT uses it to mask the action branch of action-free
samples, so their (meaningless) action tokens influence nothing.

Examples:
    >>> import torch
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import JointDiT
    >>> cfg = JOPATConfig.tiny()
    >>> dit = JointDiT(cfg)
    >>> tokens = {m: torch.randn(2, n, cfg.hidden_dim) for m, n in cfg.num_tokens.items() if m != "register"}
    >>> t = {m: torch.zeros(2, dtype=torch.long) for m in tokens}
    >>> out = dit(tokens, torch.randn(2, cfg.hidden_dim), t)
    >>> {m: tuple(v.shape) for m, v in out.items()}
    {'action': (2, 19, 128), 'latent': (2, 16, 128), 'track': (2, 40, 128)}
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from jopat_rl.config import JOPATConfig


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class TimestepEmbedder(nn.Module):
    def __init__(self, dim: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(sinusoidal_embedding(t, self.freq_dim))


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiTBlock(nn.Module):
    """Pre-norm transformer block with AdaLN-Zero (shift, scale, gate for attention and MLP)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.adaLN[-1].weight)
        nn.init.zeros_(self.adaLN[-1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.adaLN(c).chunk(6, dim=-1)
        b, n, d = x.shape
        h = modulate(self.norm1(x), shift1, scale1)
        q, k, v = self.qkv(h).view(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        x = x + gate1.unsqueeze(1) * self.proj(a.transpose(1, 2).reshape(b, n, d))
        x = x + gate2.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift2, scale2))
        return x


class JointDiT(nn.Module):
    """Denoiser ``T_theta(Z; c_t, tau_a, tau_o, tau_p)`` over already-embedded modality tokens.

    ``forward(tokens, cond, timesteps, keep=None)`` takes ``tokens[m]: [B, L_m, D]`` and
    ``timesteps[m]: long [B]`` for every modality ``m`` of the variant (in :attr:`modalities`
    order), ``cond: [B, D]`` and an optional ``keep[m]: bool [B]`` that removes modality ``m``
    of some samples as attention keys. It returns the final normalised tokens per modality.
    """

    def __init__(self, cfg: JOPATConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.hidden_dim
        counts = {m: n for m, n in cfg.num_tokens.items() if n > 0}
        self.modalities = tuple(m for m in counts if m != "register")
        # Named index ranges into the one token sequence.
        self.slices: dict[str, slice] = {}
        start = 0
        for m, n in counts.items():
            self.slices[m] = slice(start, start + n)
            start += n
        self.seq_len = start
        self.t_embedders = nn.ModuleDict({m: TimestepEmbedder(d) for m in self.modalities})
        self.cond_proj = nn.Linear(d * (1 + len(self.modalities)), d)
        self.pos_embed = nn.Parameter(torch.randn(1, self.seq_len, d) * 0.02)
        self.modality_embed = nn.ParameterDict({m: nn.Parameter(torch.randn(1, 1, d) * 0.02) for m in counts})
        self.registers = nn.Parameter(torch.randn(1, cfg.num_registers, d) * 0.02)
        self.blocks = nn.ModuleList(DiTBlock(d, cfg.num_heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_adaLN = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        nn.init.zeros_(self.final_adaLN[-1].weight)
        nn.init.zeros_(self.final_adaLN[-1].bias)

    def condition(
        self,
        cond: torch.Tensor,
        timesteps: dict[str, torch.Tensor],
        detach: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """AdaLN conditioning vector; ``detach[m]`` (bool [B]) cuts the gradient of ``emb(tau_m)``."""
        embs = [cond]
        for m in self.modalities:
            e = self.t_embedders[m](timesteps[m])
            if detach is not None and m in detach:
                e = torch.where(detach[m][:, None], e.detach(), e)
            embs.append(e)
        return self.cond_proj(torch.cat(embs, dim=-1))

    def forward(
        self,
        tokens: dict[str, torch.Tensor],
        cond: torch.Tensor,
        timesteps: dict[str, torch.Tensor],
        keep: dict[str, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        b = cond.shape[0]
        c = self.condition(cond, timesteps, detach={m: ~k for m, k in (keep or {}).items()})
        parts = [tokens[m] + self.modality_embed[m] for m in self.modalities]
        if self.cfg.num_registers:
            parts.append(self.registers.expand(b, -1, -1) + self.modality_embed["register"])
        x = torch.cat(parts, dim=1) + self.pos_embed
        attn_mask = None
        if keep is not None:
            key_keep = torch.ones(b, self.seq_len, dtype=torch.bool, device=x.device)
            for m, k in keep.items():
                key_keep[:, self.slices[m]] = k[:, None]
            attn_mask = key_keep[:, None, None, :]
        for block in self.blocks:
            x = block(x, c, attn_mask)
        shift, scale = self.final_adaLN(c).chunk(2, dim=-1)
        x = modulate(self.final_norm(x), shift, scale)
        return {m: x[:, self.slices[m]] for m in self.modalities}


__all__ = ["JointDiT", "DiTBlock", "TimestepEmbedder", "sinusoidal_embedding"]

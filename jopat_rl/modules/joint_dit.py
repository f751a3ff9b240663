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
    >>> dit = JointDiT.from_config(cfg)  # JointDiT({"action": 19, ..., "register": 4}, hidden_dim=128, ...)
    >>> tokens = {m: torch.randn(2, n, cfg.hidden_dim) for m, n in cfg.num_tokens.items() if m != "register"}
    >>> t = {m: torch.zeros(2, dtype=torch.long) for m in tokens}
    >>> out = dit(tokens, torch.randn(2, cfg.hidden_dim), t)
    >>> {m: tuple(v.shape) for m, v in out.items()}
    {'action': (2, 19, 128), 'latent': (2, 16, 128), 'track': (2, 40, 128)}
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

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


_LN_EPS = 1e-6  # LayerNorm without affine parameters: AdaLN supplies scale and shift
_GELU_APPROXIMATE = "tanh"


def mul_add(input: torch.Tensor, t1: torch.Tensor, t2: torch.Tensor) -> torch.Tensor:
    """``input + t1 * t2`` as a separate multiply and add: ``torch.addcmul`` without its fused
    multiply-add rounding (the training path's numbers)."""
    return input + t1 * t2


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, attn_mask: torch.Tensor | None = None,
              dropout_p: float = 0.0) -> torch.Tensor:
    """``F.scaled_dot_product_attention``; bf16 inputs that need gradients on the CPU run it in fp32.

    PyTorch's CPU flash-attention backward in bf16 is several times slower than in fp32 at the
    tiny preset's sizes, which undoes bf16 autocast's gain on the GEMMs (docs/performance.md has
    the measurements). Inference (no gradient) keeps bf16, whose forward is the faster one. The
    output returns in ``q``'s dtype.
    """
    if q.dtype == torch.bfloat16 and q.device.type == "cpu" and q.requires_grad:
        with torch.autocast("cpu", enabled=False):
            a = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=attn_mask,
                                               dropout_p=dropout_p)
        return a.to(q.dtype)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p)


class DiTBlock(nn.Module):
    """Pre-norm transformer block with AdaLN-Zero (shift, scale, gate for attention and MLP).

    ``forward(x, c)`` computes the modulation from ``c``. Repeated calls with the same
    conditioning (the denoising steps of a chunk) can pass precomputed inputs instead:

    * ``mod``: this call's :meth:`modulation`, computed for all steps at once;
    * ``weights``: the tensors of :meth:`linear_weights`, e.g. cast to bf16 once per chunk. Under
      autocast each ``F.linear`` would cast its fp32 weight again at every call; taking the weights
      as an argument keeps one block implementation (``torch.func.functional_call`` would swap
      the parameters in and out at every call instead, a Python cost per call that is large next
      to a small block);
    * ``fused=True``: each modulation and gated residual is one ``addcmul``. Fewer kernels, but the
      fused multiply-add rounds differently, so the default keeps a separate multiply and add and
      with them the training numbers.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        hidden = int(dim * mlp_ratio)
        # Holds the MLP's parameters (state-dict names mlp.0, mlp.2); forward applies it through
        # linear_weights so that the weights can be passed in.
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(_GELU_APPROXIMATE), nn.Linear(hidden, dim))
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.adaLN[-1].weight)
        nn.init.zeros_(self.adaLN[-1].bias)

    def modulation(self, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(shift1, 1 + scale1, gate1, shift2, 1 + scale2, gate2)``, each ``[..., B, 1, D]``, of
        ``c [..., B, D]`` (leading dims: e.g. all denoising steps of a chunk in one GEMM)."""
        shift1, scale1, gate1, shift2, scale2, gate2 = self.adaLN(c).unsqueeze(-2).chunk(6, dim=-1)
        return shift1, 1 + scale1, gate1, shift2, 1 + scale2, gate2

    def linear_weights(self) -> tuple[torch.Tensor, ...]:
        """``(qkv W, b, proj W, b, fc1 W, b, fc2 W, b)``, the argument ``weights`` of :meth:`forward`."""
        fc1, _, fc2 = self.mlp
        return (self.qkv.weight, self.qkv.bias, self.proj.weight, self.proj.bias,
                fc1.weight, fc1.bias, fc2.weight, fc2.bias)

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor | None = None,
        attn_mask: torch.Tensor | None = None,
        *,
        mod: Sequence[torch.Tensor] | None = None,
        weights: Sequence[torch.Tensor] | None = None,
        fused: bool = False,
    ) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(c) if mod is None else mod
        w = self.linear_weights() if weights is None else weights
        fma = torch.addcmul if fused else mul_add
        b, n, d = x.shape
        h = fma(shift1, F.layer_norm(x, (d,), eps=_LN_EPS), scale1)  # modulate: x * (1 + scale) + shift
        q, k, v = F.linear(h, w[0], w[1]).view(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        a = attention(q, k, v, attn_mask, self.dropout if self.training else 0.0)
        x = fma(x, gate1, F.linear(a.transpose(1, 2).reshape(b, n, d), w[2], w[3]))  # gated residual
        h = fma(shift2, F.layer_norm(x, (d,), eps=_LN_EPS), scale2)
        h = F.linear(F.gelu(F.linear(h, w[4], w[5]), approximate=_GELU_APPROXIMATE), w[6], w[7])  # self.mlp
        return fma(x, gate2, h)


class TokenConstants(NamedTuple):
    """What :meth:`JointDiT.forward` adds to, or puts in, the token sequence, for repeated calls.

    ``offsets[m]``: position + modality embedding of modality ``m``, ``[1, L_m, D]``, added to its
    tokens; ``fixed[m]``: finished sequence parts ``[B, L_m, D]`` (the registers, and the tokens of
    modalities held fixed during sampling, which are then not passed in ``tokens``).
    """

    offsets: dict[str, torch.Tensor]
    fixed: dict[str, torch.Tensor]


class JointDiT(nn.Module):
    """Denoiser ``T_theta(Z; c_t, tau_a, tau_o, tau_p)`` over already-embedded modality tokens.

    ``forward(tokens, cond, timesteps, keep=None)`` takes ``tokens[m]: [B, L_m, D]`` and
    ``timesteps[m]: long [B]`` for every modality ``m`` of the variant (in :attr:`modalities`
    order), ``cond: [B, D]`` and an optional ``keep[m]: bool [B]`` that removes modality ``m``
    of some samples as attention keys. It returns the final normalised tokens per modality.

    For repeated calls with the same conditioning (the denoising steps of one chunk) the keyword
    arguments replace per-call work by precomputed inputs: ``modulation`` (from
    :meth:`modulation`, e.g. of :meth:`step_condition`) replaces ``cond`` and ``timesteps``,
    ``constants`` (:meth:`token_constants`) the embedding sums, ``weights`` the blocks' linear
    weights and ``fused`` selects the blocks' fused arithmetic (see :class:`DiTBlock`). Without
    them, the sequence is summed in the training order, ``(tokens + modality) + position``, which
    keeps the training numbers exact; the precomputed path adds one constant per token instead.
    """

    def __init__(self, num_tokens: Mapping[str, int], *, hidden_dim: int, depth: int, num_heads: int,
                 mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        d = hidden_dim
        self.num_registers = num_tokens.get("register", 0)
        counts = {m: n for m, n in num_tokens.items() if n > 0}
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
        self.registers = nn.Parameter(torch.randn(1, self.num_registers, d) * 0.02)
        self.blocks = nn.ModuleList(DiTBlock(d, num_heads, mlp_ratio, dropout) for _ in range(depth))
        self.final_adaLN = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        nn.init.zeros_(self.final_adaLN[-1].weight)
        nn.init.zeros_(self.final_adaLN[-1].bias)

    @classmethod
    def from_config(cls, cfg: JOPATConfig, num_tokens: Mapping[str, int] | None = None) -> JointDiT:
        """The config's DiT; ``num_tokens`` (modality -> tokens, ``"register"`` last) defaults to the
        config's (:attr:`JOPATConfig.num_tokens`)."""
        return cls(cfg.num_tokens if num_tokens is None else num_tokens, hidden_dim=cfg.hidden_dim, depth=cfg.depth,
                   num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio, dropout=cfg.dropout)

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

    def step_condition(self, cond: torch.Tensor, timesteps: dict[str, torch.Tensor]) -> torch.Tensor:
        """:meth:`condition` of ``S`` steps at once: ``[S, B, D]`` for ``timesteps[m]: long [S]``
        shared by the batch.

        The projection is split column-wise, ``W [c; e] = W_c c + W_e e``, so the ``c_t`` part is
        computed once and each timestep MLP runs once on all steps; equal to :meth:`condition`
        per step up to float rounding.
        """
        d = cond.shape[-1]
        embs = torch.cat([self.t_embedders[m](timesteps[m]) for m in self.modalities], dim=-1)  # [S, M*D]
        w = self.cond_proj.weight
        return F.linear(cond, w[:, :d]) + F.linear(embs, w[:, d:], self.cond_proj.bias).unsqueeze(-2)

    def final_modulation(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(shift, 1 + scale)`` of the final layer, each ``[..., B, 1, D]``."""
        shift, scale = self.final_adaLN(c).unsqueeze(-2).chunk(2, dim=-1)
        return shift, 1 + scale

    def modulation(self, c: torch.Tensor) -> tuple[list[tuple[torch.Tensor, ...]], tuple[torch.Tensor, ...]]:
        """Every block's :meth:`DiTBlock.modulation` and the :meth:`final_modulation` of ``c``."""
        return [blk.modulation(c) for blk in self.blocks], self.final_modulation(c)

    def token_constants(self, batch: int, fixed_tokens: dict[str, torch.Tensor] | None = None) -> TokenConstants:
        """Position + modality embeddings per modality, the finished registers, and the finished
        tokens of ``fixed_tokens`` (tokeniser outputs of modalities held fixed)."""
        pos = self.pos_embed
        offsets = {m: pos[:, self.slices[m]] + self.modality_embed[m] for m in self.modalities}
        fixed = {m: t + offsets[m] for m, t in (fixed_tokens or {}).items()}
        if self.num_registers:
            sl = self.slices["register"]
            fixed["register"] = (self.registers + self.modality_embed["register"] + pos[:, sl]).expand(batch, -1, -1)
        return TokenConstants(offsets, fixed)

    def _sequence(self, tokens: dict[str, torch.Tensor], constants: TokenConstants | None) -> torch.Tensor:
        if constants is None:
            parts = [tokens[m] + self.modality_embed[m] for m in self.modalities]
            if self.num_registers:
                b = parts[0].shape[0]
                parts.append(self.registers.expand(b, -1, -1) + self.modality_embed["register"])
            return torch.cat(parts, dim=1) + self.pos_embed
        parts = [constants.fixed[m] if m in constants.fixed else tokens[m] + constants.offsets[m]
                 for m in self.modalities]
        if self.num_registers:
            parts.append(constants.fixed["register"])
        return torch.cat(parts, dim=1)

    def forward(
        self,
        tokens: dict[str, torch.Tensor],
        cond: torch.Tensor | None = None,
        timesteps: dict[str, torch.Tensor] | None = None,
        keep: dict[str, torch.Tensor] | None = None,
        *,
        modulation: tuple[Sequence[Sequence[torch.Tensor]], Sequence[torch.Tensor]] | None = None,
        constants: TokenConstants | None = None,
        weights: Sequence[Sequence[torch.Tensor]] | None = None,
        fused: bool = False,
    ) -> dict[str, torch.Tensor]:
        if modulation is None:
            c = self.condition(cond, timesteps, detach={m: ~k for m, k in (keep or {}).items()})
            modulation = self.modulation(c)
        block_mods, (shift, scale1p) = modulation
        x = self._sequence(tokens, constants)
        attn_mask = None
        if keep is not None:
            key_keep = torch.ones(x.shape[0], self.seq_len, dtype=torch.bool, device=x.device)
            for m, k in keep.items():
                key_keep[:, self.slices[m]] = k[:, None]
            attn_mask = key_keep[:, None, None, :]
        for i, block in enumerate(self.blocks):
            x = block(x, attn_mask=attn_mask, mod=block_mods[i], weights=None if weights is None else weights[i],
                      fused=fused)
        fma = torch.addcmul if fused else mul_add
        x = fma(shift, F.layer_norm(x, x.shape[-1:], eps=_LN_EPS), scale1p)
        return {m: x[:, self.slices[m]] for m in self.modalities}


__all__ = ["JointDiT", "DiTBlock", "TokenConstants", "TimestepEmbedder", "attention", "sinusoidal_embedding"]

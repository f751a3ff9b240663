"""Fast DDIM sampling of action chunks: same model, same numbers, less work per step.

:class:`FastSampler` draws exactly what :meth:`JOPATWorldModel.sample` draws (same noise, same
schedule, same fixed-modality semantics; ``tests/test_fast_sampling.py`` checks agreement
within 1e-4 in fp32), but computes only what changes between the denoising steps:

* **once per chunk**: the observation encoder and ``c_t`` (as the reference path already does);
  the ``c_t`` part of ``JointDiT.cond_proj`` (the projection is split column-wise into a ``c_t``
  block and a timestep block, ``W [c; e] = W_c c + W_e e``); the timestep embeddings of all
  inference steps (one batched MLP call per modality instead of one per step); and the AdaLN
  modulations of every block for all steps at once (one ``[steps * B, D] x [D, 6D]`` GEMM per
  block instead of ``steps`` GEMVs, so the largest weight matrices of the DiT are read once per
  chunk instead of once per step);
* **once per model call**: registers + modality embedding + position embedding are summed into
  one constant per token, and the tokens of a *fixed* modality (e.g. the given actions of forward
  dynamics) are tokenised once, not at every step;
* **per step only**: tokenise the noisy modalities, the transformer blocks (``addcmul`` for the
  modulation and the gated residuals), the heads of the *sampled* modalities, and the DDIM update
  with per-step coefficients precomputed as Python floats. The visibility head runs at the last
  step only (the only one whose logits are returned).

The Conv3d patchifiers have kernel = stride, so they are evaluated as a reshape plus one GEMM.

Standard tools, each optional and measured in ``benchmarks/bench_sampling.py``:

* ``torch.inference_mode`` always;
* ``compile="step"`` compiles one denoising step (one graph reused by all steps; a second for the
  last step, which also runs the visibility head), ``compile="loop"`` the whole 10-step loop;
* ``sdpa_backends``: restrict ``scaled_dot_product_attention`` to the given backends
  (``torch.nn.attention.SDPBackend`` names, e.g. ``("FLASH_ATTENTION",)``);
* ``autocast_dtype=torch.bfloat16``: the network runs under autocast, the DDIM update stays fp32;
  the transformer blocks' weights are cast once per chunk instead of at every step;
* ``cuda_graph=True`` (CUDA only): the encoder and the whole sampling loop are captured in one
  CUDA graph per (batch size, fixed modalities) and replayed.

The constants are recomputed from the live parameters at every call (they cost a few small
GEMMs), so a sampler never goes stale after an optimiser step or ``load_state_dict``. Inference
only: dropout is not applied (``model.eval()`` semantics).

Examples:
    >>> import torch
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import JOPATWorldModel
    >>> from jopat_rl.modules.fast_sampling import FastSampler
    >>> model = JOPATWorldModel(JOPATConfig.tiny()).eval()
    >>> fast = FastSampler(model)
    >>> out = fast.predict(torch.zeros(2, 2, 3, 64, 64, dtype=torch.uint8))
    >>> out["action"].shape, out["visibility"].shape
    (torch.Size([2, 19, 4]), torch.Size([2, 19, 100]))
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F

from jopat_rl.modules.patching import patchify_3d
from jopat_rl.modules.track_patchifier import tracks_to_grid

COMPILE_SCOPES = (None, "step", "loop")


class FastSampler:
    """Optimised ``sample`` / ``predict`` for a :class:`~jopat_rl.modules.JOPATWorldModel`.

    Args:
        model: the world model; its parameters are used live (nothing is copied).
        compile: ``None`` (eager), ``"step"`` (``torch.compile`` one denoising step) or
            ``"loop"`` (compile the whole loop, per-chunk constants included).
        compile_kwargs: extra keyword arguments of ``torch.compile`` (e.g. ``mode``).
        sdpa_backends: names of ``torch.nn.attention.SDPBackend`` members to allow, or ``None``
            for PyTorch's own choice.
        autocast_dtype: e.g. ``torch.bfloat16`` to run the network under autocast.
        cuda_graph: capture encoder + sampling loop in a CUDA graph (CUDA devices only).
    """

    def __init__(
        self,
        model,
        *,
        compile: str | None = None,
        compile_kwargs: Mapping | None = None,
        sdpa_backends: Sequence[str] | None = None,
        autocast_dtype: torch.dtype | None = None,
        cuda_graph: bool = False,
    ):
        if compile not in COMPILE_SCOPES:
            raise ValueError(f"compile={compile!r} is not one of {COMPILE_SCOPES}")
        self.model = model
        self.cfg = model.cfg
        self.compile = compile
        self.sdpa_backends = tuple(sdpa_backends) if sdpa_backends else None
        self.autocast_dtype = autocast_dtype
        self.cuda_graph = cuda_graph
        sampler = model.sampler
        self.num_steps = sampler.num_inference_steps
        self.clip = dict(sampler.clip_sample)
        a_t = sampler._alpha_t.detach().double().cpu().tolist()
        a_p = sampler._alpha_prev.detach().double().cpu().tolist()
        # x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t);  x_prev = sqrt(a_p) x0 + sqrt(1 - a_p) eps
        self._x0_coef = [(1 / math.sqrt(a), -math.sqrt(1 - a) / math.sqrt(a)) for a in a_t]
        self._prev_coef = [(math.sqrt(p), math.sqrt(1 - p)) for p in a_p]
        # Unclipped modalities fold both into x_prev = c1 x + c2 eps.
        self._direct_coef = [
            (sp / math.sqrt(a), s1p - sp * math.sqrt(1 - a) / math.sqrt(a))
            for a, (sp, s1p) in zip(a_t, self._prev_coef)
        ]
        self._step_fn = self._denoise_step
        self._loop_fn = self._loop
        kw = dict(compile_kwargs or {})
        kw.setdefault("dynamic", False)
        if compile == "step":
            self._step_fn = torch.compile(self._denoise_step, **kw)
        elif compile == "loop":
            self._loop_fn = torch.compile(self._loop, **kw)
        self._graphs: dict = {}
        self._offsets: dict = {}

    # --- contexts ---------------------------------------------------------------------------
    def _contexts(self, device: torch.device) -> contextlib.ExitStack:
        stack = contextlib.ExitStack()
        stack.enter_context(torch.inference_mode())
        if self.sdpa_backends:
            from torch.nn.attention import SDPBackend, sdpa_kernel

            stack.enter_context(sdpa_kernel([getattr(SDPBackend, n) for n in self.sdpa_backends]))
        if self.autocast_dtype is not None:
            stack.enter_context(torch.autocast(device.type, dtype=self.autocast_dtype))
        return stack

    # --- per-chunk constants ------------------------------------------------------------------
    def _scale_offsets(self, device: torch.device):
        """``1`` at the scale slots of the (shift, scale, gate) modulations; made once per device
        (outside any CUDA-graph capture, which forbids host-to-device copies)."""
        key = str(device)
        if key not in self._offsets:
            with torch.inference_mode(False), torch.no_grad():
                one6 = torch.tensor([0.0, 1.0, 0.0, 0.0, 1.0, 0.0]).view(1, 6, 1, 1, 1).to(device)
                one2 = torch.tensor([0.0, 1.0]).view(1, 2, 1, 1, 1).to(device)
            self._offsets[key] = (one6, one2)
        return self._offsets[key]

    def _constants(self, cond: torch.Tensor, fixed_names: frozenset) -> dict:
        """Everything that is the same for all denoising steps of one chunk."""
        model, dit = self.model, self.model.dit
        d = self.cfg.hidden_dim
        steps = self.num_steps
        ts = model.sampler.inference_timesteps.to(cond.device)
        embs = []
        for m in dit.modalities:
            t = torch.zeros_like(ts) if m in fixed_names else ts
            embs.append(dit.t_embedders[m](t))  # [S, D]: all steps in one MLP call
        w = dit.cond_proj.weight
        t_part = F.linear(torch.cat(embs, dim=-1), w[:, d:], dit.cond_proj.bias)  # [S, D]
        c_part = F.linear(cond, w[:, :d])  # [B, D], c_t once per chunk
        c = F.silu(c_part.unsqueeze(0) + t_part.unsqueeze(1))  # [S, B, D], SiLU of AdaLN input
        b = cond.shape[0]
        one6, one2 = self._scale_offsets(c.device)
        mods = []
        for blk in dit.blocks:
            lin = blk.adaLN[-1]
            m6 = F.linear(c, lin.weight, lin.bias).view(steps, b, 6, d).permute(0, 2, 1, 3).unsqueeze(3)
            mods.append(m6 + one6.to(m6.dtype))  # [S, 6, B, 1, D], scales as (1 + scale)
        lin = dit.final_adaLN[-1]
        fin = F.linear(c, lin.weight, lin.bias).view(steps, b, 2, d).permute(0, 2, 1, 3).unsqueeze(3)
        fin = fin + one2.to(fin.dtype)
        pos = dit.pos_embed[0]
        tok_const = {m: pos[dit.slices[m]] + dit.modality_embed[m][0] for m in dit.modalities}
        registers = None
        if self.cfg.num_registers:
            sl = dit.slices["register"]
            registers = (dit.registers[0] + dit.modality_embed["register"][0] + pos[sl]).expand(b, -1, -1)
        return {"mods": mods, "fin": fin, "tok_const": tok_const, "registers": registers,
                "weights": self._block_weights()}

    def _block_weights(self) -> list[tuple[torch.Tensor, ...]]:
        """Per block ``(qkv W, b, proj W, b, fc1 W, b, fc2 W, b)``, cast once per chunk.

        Under autocast, ``F.linear`` would cast each fp32 weight at every call, i.e. at every
        denoising step (on the CPU it does not reuse its cast cache in inference mode); casting
        here reads the live parameters once per chunk, so the sampler still never goes stale.
        """
        dt = self.autocast_dtype
        out = []
        for blk in self.model.dit.blocks:
            ts = (blk.qkv.weight, blk.qkv.bias, blk.proj.weight, blk.proj.bias,
                  blk.mlp[0].weight, blk.mlp[0].bias, blk.mlp[2].weight, blk.mlp[2].bias)
            out.append(tuple(t.to(dt) for t in ts) if dt is not None and ts[0].is_floating_point() else ts)
        return out

    # --- tokenisers and the network -------------------------------------------------------------
    def _tokenize(self, m: str, x: torch.Tensor, const: torch.Tensor) -> torch.Tensor:
        model, cfg = self.model, self.cfg
        if m == "action":
            tok = model.action_in(x)
        elif m == "latent":
            conv = model.latent_in.conv
            p = patchify_3d(x.transpose(1, 2), cfg.latent_patch)
            tok = F.linear(p, conv.weight.flatten(1), conv.bias)
        else:
            conv = model.track_in.conv
            g = tracks_to_grid(x, cfg.track_grid, cfg.track_time_padding)
            tok = F.linear(patchify_3d(g, cfg.track_patch), conv.weight.flatten(1), conv.bias)
        return tok + const

    def _block(self, blk, w: tuple, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        heads = blk.num_heads
        h = torch.addcmul(mod[0], F.layer_norm(x, (d,), eps=1e-6), mod[1])
        q, k, v = F.linear(h, w[0], w[1]).view(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v)
        x = torch.addcmul(x, mod[2], F.linear(a.transpose(1, 2).reshape(b, n, d), w[2], w[3]))
        h = torch.addcmul(mod[3], F.layer_norm(x, (d,), eps=1e-6), mod[4])
        h = F.linear(F.gelu(F.linear(h, w[4], w[5]), approximate="tanh"), w[6], w[7])
        return torch.addcmul(x, mod[5], h)

    def _denoise_step(self, x: dict, fixed_tokens: dict, tok_const: dict, registers, weights: list, mods: list, fin,
                      last: bool) -> dict:
        """Noise predictions of the sampled modalities for one step (+ visibility if ``last``).

        ``mods[j]`` and ``fin`` are this step's modulations; passing tensors (not the step index)
        lets one compiled graph serve every step.
        """
        model, dit = self.model, self.model.dit
        parts = []
        for m in dit.modalities:
            parts.append(fixed_tokens[m] if m in fixed_tokens else self._tokenize(m, x[m], tok_const[m]))
        if registers is not None:
            parts.append(registers)
        h = torch.cat(parts, dim=1)
        for blk, w, mod in zip(dit.blocks, weights, mods):
            h = self._block(blk, w, h, mod)
        h = torch.addcmul(fin[0], F.layer_norm(h, (h.shape[-1],), eps=1e-6), fin[1])
        out = {}
        heads = {"action": "action_head", "latent": "latent_head", "track": "track_head"}
        for m in x:
            out[m] = getattr(model, heads[m])(h[:, dit.slices[m]])
        if last and self.cfg.has_visibility:
            out["visibility"] = model.visibility_head(h[:, dit.slices["track"]])
        return out

    def _ddim(self, m: str, x: torch.Tensor, eps: torch.Tensor, i: int) -> torch.Tensor:
        eps = eps.to(x.dtype)
        clip = self.clip.get(m)
        if clip is None:
            c1, c2 = self._direct_coef[i]
            return torch.add(x * c1, eps, alpha=c2)
        a, bcoef = self._x0_coef[i]
        x0 = torch.add(x * a, eps, alpha=bcoef).clamp(-clip, clip)
        p1, p2 = self._prev_coef[i]
        return torch.add(x0 * p1, eps, alpha=p2)

    def _loop(self, cond: torch.Tensor, noise: dict, fixed: dict) -> dict:
        const = self._constants(cond, frozenset(fixed))
        fixed_tokens = {m: self._tokenize(m, v, const["tok_const"][m]) for m, v in fixed.items()}
        x = dict(noise)
        extra = {}
        for i in range(self.num_steps):
            last = i == self.num_steps - 1
            mods = [m6[i] for m6 in const["mods"]]
            out = self._step_fn(x, fixed_tokens, const["tok_const"], const["registers"], const["weights"], mods,
                                const["fin"][i], last)
            x = {m: self._ddim(m, v, out[m], i) for m, v in x.items()}
            if last and "visibility" in out:
                extra["visibility"] = out["visibility"].float()
        return {**x, **{m: v for m, v in fixed.items()}, **extra}

    # --- public API -------------------------------------------------------------------------------
    def _prepare(self, cond, fixed, noise, generator):
        model = self.model
        fixed = model.check_fixed(fixed)
        if noise is None:
            noise = model.initial_noise(cond, fixed, generator)
        noise = dict(noise)
        overlap = set(fixed) & set(noise)
        if overlap:
            raise ValueError(f"modalities {sorted(overlap)} are both sampled and fixed")
        if not noise:
            raise ValueError("nothing to sample: `noise` is empty")
        return fixed, noise

    def sample(self, cond, fixed=None, noise=None, generator=None) -> dict[str, torch.Tensor]:
        """Same contract as :meth:`JOPATWorldModel.sample` (normalised units)."""
        fixed, noise = self._prepare(cond, fixed, noise, generator)
        self._scale_offsets(cond.device)  # eager, before any compiled or captured region
        with self._contexts(cond.device):
            return self._loop_fn(cond, noise, fixed)

    def predict(self, pixels_history, state=None, task_index=None, generator=None, fixed_action=None):
        """Same contract as :meth:`JOPATWorldModel.predict` (raw units)."""
        model = self.model
        if self.cuda_graph and pixels_history.device.type == "cuda":
            return self._predict_graphed(pixels_history, state, task_index, generator, fixed_action)
        with self._contexts(pixels_history.device):
            cond = model.encode_observation(pixels_history, state, task_index)
            fixed = None if fixed_action is None else {"action": model.action_norm.normalize(fixed_action)}
        out = self.sample(cond.float(), fixed=fixed, generator=generator)
        return self._to_raw(out)

    def _to_raw(self, out: dict) -> dict:
        model = self.model
        out["action"] = model.action_norm.denormalize(out["action"])
        if "track" in out:
            out["track"] = model.denormalize_tracks(out["track"])
        return out

    # --- CUDA graphs ---------------------------------------------------------------------------------
    def _predict_graphed(self, pixels_history, state, task_index, generator, fixed_action):
        """Encoder + loop replayed from one CUDA graph per (shapes, fixed modalities)."""
        model = self.model
        b = pixels_history.shape[0]
        fixed_names = () if fixed_action is None else ("action",)
        key = (tuple(pixels_history.shape), pixels_history.dtype, fixed_names, state is None, task_index is None)
        shapes = {m: s for m, s in model.sample_shapes(b).items() if m not in fixed_names}
        noise = {m: torch.randn(s, generator=generator, device=pixels_history.device) for m, s in shapes.items()}
        entry = self._graphs.get(key)
        self._scale_offsets(pixels_history.device)
        if entry is None:
            entry = self._capture(pixels_history, state, task_index, fixed_action, noise)
            self._graphs[key] = entry
        graph, static_in, static_out = entry
        static_in["pixels"].copy_(pixels_history)
        if state is not None:
            static_in["state"].copy_(state)
        if task_index is not None:
            static_in["task"].copy_(task_index)
        if fixed_action is not None:
            static_in["fixed_action"].copy_(fixed_action)
        for m, v in noise.items():
            static_in["noise"][m].copy_(v)
        graph.replay()
        return self._to_raw({k: v.clone() for k, v in static_out.items()})

    def _capture(self, pixels, state, task_index, fixed_action, noise):
        model = self.model
        static_in = {
            "pixels": pixels.clone(),
            "state": None if state is None else state.clone(),
            "task": None if task_index is None else task_index.clone(),
            "fixed_action": None if fixed_action is None else fixed_action.clone(),
            "noise": {m: v.clone() for m, v in noise.items()},
        }

        def run():
            with self._contexts(pixels.device):
                cond = model.encode_observation(static_in["pixels"], static_in["state"], static_in["task"]).float()
                fixed = {}
                if static_in["fixed_action"] is not None:
                    fixed["action"] = model.action_norm.normalize(static_in["fixed_action"])
                return self._loop_fn(cond, dict(static_in["noise"]), fixed)

        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):  # warm-up: cuBLAS handles, autotuning, compile
                run()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            static_out = run()
        return graph, static_in, static_out


def fast_sampler(model, **kwargs) -> FastSampler:
    """The :class:`FastSampler` cached on ``model`` for these options (built on first use).

    It is stored outside the module tree, so ``state_dict`` and ``parameters`` are unchanged.
    """
    key = tuple(sorted((k, repr(v)) for k, v in kwargs.items()))
    cache = model.__dict__.setdefault("_fast_samplers", {})
    if key not in cache:
        cache[key] = FastSampler(model, **kwargs)
    return cache[key]


__all__ = ["FastSampler", "fast_sampler"]

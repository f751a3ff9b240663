"""Fast DDIM sampling of action chunks: same model, same numbers, less work per step.

:class:`FastSampler` draws exactly what :meth:`JOPATWorldModel.sample` draws (same noise, same
schedule, same fixed-modality semantics; ``tests/test_fast_sampling.py`` checks agreement
within 1e-4 in fp32). It runs the model's own modules (tokenisers, the ``JointDiT`` and its
blocks, heads) and feeds them precomputed inputs, so that only what changes between the
denoising steps is computed per step:

* **once per chunk**: the observation encoder and ``c_t`` (as the reference path already does);
  the AdaLN input of all inference steps (:meth:`JointDiT.step_condition`: ``c_t``'s part of
  ``cond_proj`` once, each timestep MLP once on all steps); and the AdaLN modulations of every
  block for all steps at once (:meth:`DiTBlock.modulation` on ``[steps, B, D]``: one
  ``[steps * B, D] x [D, 6D]`` GEMM per block instead of ``steps`` GEMVs, so the largest weight
  matrices of the DiT are read once per chunk instead of once per step);
* **once per model call**: registers + modality embedding + position embedding are summed into
  one constant per token, and the tokens of a *fixed* modality (e.g. the given actions of forward
  dynamics) are tokenised once, not at every step (:meth:`JointDiT.token_constants`);
* **per step only**: tokenise the noisy modalities (the kernel = stride Conv3d patchifiers as one
  GEMM, ``gemm=True``), the transformer blocks (``fused=True``: ``addcmul`` for the modulation and
  the gated residuals), the heads of the *sampled* modalities, and the sampler's own DDIM update
  (:meth:`DDIMSampler.step`). The visibility head runs at the last step only (the
  only one whose logits are returned).

Standard tools, each optional and measured in ``benchmarks/bench_sampling.py``:

* ``torch.inference_mode`` always;
* ``compile="step"`` compiles one denoising step (one graph reused by all steps; a second for the
  last step, which also runs the visibility head), ``compile="loop"`` the whole loop;
* ``sdpa_backends``: restrict ``scaled_dot_product_attention`` to the given backends
  (``torch.nn.attention.SDPBackend`` names, e.g. ``("FLASH_ATTENTION",)``);
* ``autocast_dtype=torch.bfloat16``: the network runs under autocast, the DDIM update stays fp32;
  the blocks' linear weights are cast once per chunk and passed to the blocks (``weights=``),
  because autocast would cast each fp32 weight again at every step (on the CPU it does not reuse
  its cast cache in inference mode);
* ``cuda_graph=True`` (CUDA only): the encoder and the whole sampling loop are captured in one
  CUDA graph per (batch size, fixed modalities) and replayed.

The constants are recomputed from the live parameters at every call (they cost a few small
GEMMs), so a sampler never goes stale after an optimiser step or ``load_state_dict``. Inference
only (no autograd); dropout follows the module's mode as in :meth:`JOPATWorldModel.sample`, so
sample from an ``eval()`` model.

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
from collections.abc import Mapping, Sequence

import torch

from jopat_rl.devices import check_generator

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
        sampler = model.sampler
        self.model = model
        self.cfg = model.cfg
        self.compile = compile
        self.sdpa_backends = tuple(sdpa_backends) if sdpa_backends else None
        self.autocast_dtype = autocast_dtype
        self.cuda_graph = cuda_graph
        self.num_steps = sampler.num_inference_steps
        self.clip = dict(sampler.clip_sample)
        self._step_fn = self._denoise_step
        self._loop_fn = self._loop
        kw = dict(compile_kwargs or {})
        kw.setdefault("dynamic", False)
        if compile == "step":
            self._step_fn = torch.compile(self._denoise_step, **kw)
        elif compile == "loop":
            self._loop_fn = torch.compile(self._loop, **kw)
        self._graphs: dict = {}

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
    def _constants(self, cond: torch.Tensor, fixed: dict) -> dict:
        """Everything that is the same for all denoising steps of one chunk."""
        dit = self.model.dit
        ts = self.model.sampler.inference_timesteps.to(cond.device)
        timesteps = {m: torch.zeros_like(ts) if m in fixed else ts for m in dit.modalities}
        c = dit.step_condition(cond, timesteps)  # [S, B, D]
        # [S, 6, B, 1, D] per block and [S, 2, B, 1, D]: step i is one index away.
        mods = [torch.stack(blk.modulation(c), dim=1) for blk in dit.blocks]
        final = torch.stack(dit.final_modulation(c), dim=1)
        fixed_tokens = {m: self._tokenize(m, v) for m, v in fixed.items()}
        return {"mods": mods, "final": final, "constants": dit.token_constants(cond.shape[0], fixed_tokens),
                "weights": self._block_weights()}

    def _block_weights(self) -> list[tuple[torch.Tensor, ...]]:
        """Per block :meth:`DiTBlock.linear_weights`, cast to the autocast dtype if there is one.

        Read once per chunk (not once per step and block) from the live parameters, so the
        sampler never goes stale.
        """
        dt = self.autocast_dtype
        out = []
        for blk in self.model.dit.blocks:
            ws = blk.linear_weights()
            out.append(tuple(w.to(dt) for w in ws) if dt is not None and ws[0].is_floating_point() else ws)
        return out

    # --- the network ----------------------------------------------------------------------------
    def _tokenize(self, m: str, x: torch.Tensor) -> torch.Tensor:
        return self.model.parts[m].tokenize(x, fast=True)

    def _denoise_step(self, x: dict, constants, weights, mods: list, final, last: bool) -> dict:
        """Predictions of the sampled modalities for one step (+ the output parts', e.g. visibility, if ``last``).

        ``mods[j]`` and ``final`` are this step's modulations; passing tensors (not the step index)
        lets one compiled graph serve every step.
        """
        parts = self.model.parts
        tokens = {m: self._tokenize(m, v) for m, v in x.items()}
        h = self.model.dit(tokens, modulation=(mods, final), constants=constants, weights=weights, fused=True)
        out = {m: parts[m].decode(h[m]) for m in x}
        if last:
            out.update({n: p.decode(h[p.source]) for n, p in parts.items() if not p.diffused})
        return out

    def _ddim(self, m: str, x: torch.Tensor, out: torch.Tensor, i: int) -> torch.Tensor:
        """The reference DDIM update (:meth:`DDIMSampler.step`), in ``x``'s dtype (fp32 under autocast)."""
        s = self.model.sampler
        return s.step(x, out.to(x.dtype), s._alpha_t[i], s._alpha_prev[i], self.clip.get(m), s.prediction_type_of(m))

    def _loop(self, cond: torch.Tensor, noise: dict, fixed: dict) -> dict:
        const = self._constants(cond, fixed)
        x = dict(noise)
        extra = {}
        for i in range(self.num_steps):
            last = i == self.num_steps - 1
            mods = [m6[i] for m6 in const["mods"]]
            out = self._step_fn(x, const["constants"], const["weights"], mods, const["final"][i], last)
            x = {m: self._ddim(m, v, out[m], i) for m, v in x.items()}
            if last:
                extra = {n: v.float() for n, v in out.items() if n not in x}
        return {**x, **fixed, **extra}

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
        return self.model.to_raw(out)

    # --- CUDA graphs ---------------------------------------------------------------------------------
    def _predict_graphed(self, pixels_history, state, task_index, generator, fixed_action):
        """Encoder + loop replayed from one CUDA graph per (shapes, fixed modalities)."""
        model = self.model
        b = pixels_history.shape[0]
        fixed_names = () if fixed_action is None else ("action",)
        key = (tuple(pixels_history.shape), pixels_history.dtype, fixed_names, state is None, task_index is None)
        shapes = {m: s for m, s in model.sample_shapes(b).items() if m not in fixed_names}
        check_generator(generator, pixels_history.device)
        noise = {m: torch.randn(s, generator=generator, device=pixels_history.device) for m, s in shapes.items()}
        entry = self._graphs.get(key)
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

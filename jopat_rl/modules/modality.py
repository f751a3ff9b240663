"""ModalityPart: one modality of the joint denoiser, with everything the model and the loss need of it.

A part owns its tokeniser (diffused variable -> tokens ``[B, L, D]``), its output head (tokens ->
prediction), its normalisation (raw units <-> the diffused variable), the batch key of its target
and its loss weight. :class:`~jopat_rl.modules.JOPATWorldModel` holds its parts by name and loops
over them; :class:`~jopat_rl.objectives.JOPATLoss` asks each for its target and its loss terms. The
built-in parts (actions, latents, tracks, visibility) are in :mod:`jopat_rl.modules.parts`; a new
modality is a subclass defined anywhere, passed as ``JOPATWorldModel(cfg, parts={...})``.

This is JOPAT's own code: diffusers and TorchRL have no notion of several jointly denoised
modalities, each with its own tokeniser, timestep and target.

Two kinds of part:

* diffused (``diffused = True``): noised and denoised (its own timestep, its tokens in the DiT's
  sequence, ``num_tokens`` of them, sampled with shape ``sample_shape``);
* outputs (``diffused = False``): a head over another part's tokens (``source``), e.g. visibility
  logits read from the track tokens; trained, never noised.

The model registers a part's child modules on itself (:meth:`ModalityPart.registered_modules`),
under ``{name}_in`` (the ``tokenizer``), ``{name}_head`` (the ``head``) and ``{name}_{child}`` (any
other child), so the state-dict keys stay those of the flat model: ``action_in.*``,
``track_head.*`` ... The part itself is not a child of the model, so it may hold parameters and
buffers only in child modules.

Examples:
    >>> import torch
    >>> from torch import nn
    >>> part = ModalityPart("proprio", nn.Linear(3, 8), nn.Linear(8, 3), sample_shape=(5, 3), num_tokens=5,
    ...                     target_key="future_proprio")
    >>> sorted(part.registered_modules())
    ['proprio_head', 'proprio_in']
    >>> part.decode(part.tokenize(torch.zeros(2, 5, 3))).shape
    torch.Size([2, 5, 3])
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from jopat_rl.validation import check_finite, require

# The loss resolves a part's key names through its _AcceptedKeys (so set_keys renames them); a name
# that is no accepted key is used as the batch key itself.
KeyOf = Callable[[str], NestedKey]


def masked_mean(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``err`` over the entries where ``mask`` (broadcast from the left) is True.

    An all-False mask gives an exact 0 with zero gradient, not NaN.
    """
    mask = mask.reshape(mask.shape + (1,) * (err.ndim - mask.ndim)).to(err.dtype)
    denom = mask.expand_as(err).sum().clamp(min=1.0)
    return (err * mask).sum() / denom


def optional_mask(td: TensorDictBase, key: NestedKey | None, shape: tuple, device, default: bool = True) -> torch.Tensor:
    """A boolean mask entry reshaped to ``shape``, or ``default`` everywhere when absent (or ``key`` is None)."""
    mask = None if key is None else td.get(key, None)
    if mask is None:
        return torch.full(shape, default, dtype=torch.bool, device=device)
    if mask.numel() != torch.Size(shape).numel():
        raise ValueError(f"key {key!r}: expected shape {list(shape)}, got {list(mask.shape)}")
    return mask.reshape(shape).bool()


class ModalityPart(nn.Module):
    """One modality: tokeniser, head, normalisation, target key and loss weight.

    Args:
        name: the modality's key in the model's dicts (``"action"``, ``"track"``, ...); the loss term
            is ``loss_{name}``.
        tokenizer: ``x [B, *sample_shape] -> tokens [B, num_tokens, D]`` (None for an output part).
        head: ``tokens [B, num_tokens, D] -> prediction`` of the diffused variable's shape.
        sample_shape: per-sample shape of the diffused variable.
        num_tokens: how many tokens the tokeniser makes.
        loss_weight: the default weight of ``loss_{name}`` (:class:`~jopat_rl.objectives.JOPATLoss`
            takes others as arguments).
        target_key: the batch key of the raw target (or the name of a JOPATLoss accepted key).
        mask_key: optional batch key of a ``bool [B]`` (or ``[B, ...]``) validity mask.
        clip: clamp of the predicted clean sample at sampling time (None: none).

    Subclasses override :meth:`normalize` / :meth:`denormalize` (identity here), :meth:`target`
    and :meth:`loss_terms` where the default (read, check finite, normalise; masked MSE) does not fit.
    """

    diffused = True
    source: str | None = None  # output parts: the part whose tokens the head reads
    # state-dict name of a child where it is not {name}_{child} (tokenizer: {name}_in)
    _registered_names: dict[str, str] = {}

    def __init__(self, name: str, tokenizer: nn.Module | None = None, head: nn.Module | None = None, *,
                 sample_shape: tuple[int, ...] = (), num_tokens: int = 0, loss_weight: float = 1.0,
                 target_key: str | None = None, mask_key: str | None = None, clip: float | None = None):
        super().__init__()
        self.name = name
        self.sample_shape = tuple(sample_shape)
        self.num_tokens = num_tokens
        self.loss_weight = float(loss_weight)
        self.target_key = target_key
        self.mask_key = mask_key
        self.clip = clip
        if tokenizer is not None:
            self.tokenizer = tokenizer
        if head is not None:
            self.head = head

    # --- the model's side -----------------------------------------------------------------------
    def registered_modules(self) -> dict[str, nn.Module]:
        """``{state-dict name: module}`` of this part's children, as the world model registers them."""
        out = {}
        for child, module in self.named_children():
            default = f"{self.name}_in" if child == "tokenizer" else f"{self.name}_{child}"
            out[self._registered_names.get(child, default)] = module
        return out

    def tokenize(self, x: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """Tokens of ``x``; ``fast=True`` lets a Conv3d patchifier run as one GEMM (``accepts_gemm``)."""
        if fast and getattr(self.tokenizer, "accepts_gemm", False):
            return self.tokenizer(x, gemm=True)
        return self.tokenizer(x)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.head(tokens)

    def normalize(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw units -> the diffused variable."""
        return raw

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """The diffused variable -> raw units."""
        return x

    # --- the loss's side ------------------------------------------------------------------------
    def in_keys(self) -> tuple[str, ...]:
        """Key names the loss reads (resolved through its accepted keys)."""
        return () if self.target_key is None else (self.target_key,)

    def windows(self, td: TensorDictBase, key: KeyOf) -> list[tuple[NestedKey, tuple, str]]:
        """``(key, per-sample shape, what sets it)`` of each batch entry whose shape the loss checks."""
        return [(key(k), self.sample_shape, f"{self.name} sample_shape={self.sample_shape}") for k in self.in_keys()]

    def target(self, td: TensorDictBase, key: KeyOf, action_free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The clean normalised target ``x0`` and its validity mask (broadcast from the left) of a batch.

        ``action_free``: ``bool [B]``, the samples without action labels (only the action part uses it).
        """
        k = key(self.target_key)
        raw = require(td, k)
        check_finite(str(k), raw)
        mask_key = None if self.mask_key is None else key(self.mask_key)
        return self.normalize(raw.float()), optional_mask(td, mask_key, action_free.shape, raw.device)

    def loss_terms(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{"loss_{name}": unweighted loss, ...metrics}``; the loss applies the weight."""
        return {f"loss_{self.name}": masked_mean((pred - target).pow(2), mask)}


__all__ = ["ModalityPart", "masked_mean", "optional_mask", "KeyOf"]

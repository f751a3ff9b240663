"""Task conditioning: which of the suite's tasks the policy is doing, fused into ``c_t``.

LIBERO suites hold 10 tasks each and LIBERO-Goal shares one scene across them, so a
multi-task policy must be told its task. Both encoders map a ``task_index`` (an index into
``JOPATConfig.task_names``) to a vector:

* :class:`TaskEmbedding`: the weight-free default, one learned vector per task string.
* :class:`TextTaskEncoder`: a frozen Hugging Face text encoder (UWM uses CLIP) loaded from a
  local folder, never downloaded. The finite set of task strings is encoded once at
  construction, so sampling costs a table lookup; a learned linear layer adapts it.

:func:`task_index_of` turns task strings into indices for datasets and envs.
"""

from __future__ import annotations

import os
import unicodedata
from collections.abc import Sequence

import torch
from torch import nn

from jopat_rl.config import JOPATConfig


def task_index_of(task_names: Sequence[str], tasks: str | Sequence[str]) -> torch.Tensor:
    """Indices of ``tasks`` in ``task_names``, with an error naming any unknown task. Strings are
    compared in Unicode NFC, so ``"café"`` typed precomposed or decomposed is the same task."""
    single = isinstance(tasks, str)
    tasks = [tasks] if single else list(tasks)
    lookup = {unicodedata.normalize("NFC", name): i for i, name in enumerate(task_names)}
    unknown = [t for t in tasks if not isinstance(t, str) or unicodedata.normalize("NFC", t) not in lookup]
    if unknown:
        raise KeyError(f"unknown task strings {unknown[:3]} (ascii: {[ascii(t) for t in unknown[:3]]}); the config "
                       f"knows {len(lookup)}: {list(task_names)[:5]}")
    idx = torch.tensor([lookup[unicodedata.normalize("NFC", t)] for t in tasks], dtype=torch.long)
    return idx[0] if single else idx


class TaskEmbedding(nn.Module):
    """One learned vector per task string."""

    def __init__(self, num_tasks: int, dim: int = 128):
        super().__init__()
        self.out_dim = dim
        self.embedding = nn.Embedding(num_tasks, dim)

    def forward(self, task_index: torch.Tensor) -> torch.Tensor:
        _check_index(task_index, self.embedding.num_embeddings)
        return self.embedding(task_index.long())


class TextTaskEncoder(nn.Module):
    """Frozen text features of each task string (local Hugging Face folder), plus a learned projection.

    Args:
        path: local folder with a tokenizer and a text model (e.g. ``openai/clip-vit-base-patch32``
            saved with ``save_pretrained``). Requires ``transformers`` (``pip install jopat-rl[text]``).
        task_names: every task string the policy may be asked to do.
    """

    def __init__(self, path: str | os.PathLike, task_names: Sequence[str], dim: int = 128):
        super().__init__()
        if not os.path.isdir(path):
            raise FileNotFoundError(f"text_encoder_path {path!r} is not a local folder")
        try:
            from transformers import AutoModel, AutoTokenizer
        except ImportError as err:  # pragma: no cover - depends on the install
            raise ImportError("task_conditioning='text' needs transformers: pip install 'jopat-rl[text]'") from err
        # trust_remote_code=False: a folder that declares its own code is refused, never run (nor asked about)
        tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True, trust_remote_code=False)
        model = AutoModel.from_pretrained(path, local_files_only=True, trust_remote_code=False).eval()
        with torch.no_grad():
            tokens = tokenizer(list(task_names), padding=True, return_tensors="pt")
            if hasattr(model, "get_text_features"):  # CLIP: the projected pooled feature
                feats = model.get_text_features(**tokens)
            else:  # any encoder: mean over non-padding tokens
                hidden = model(**tokens).last_hidden_state
                mask = tokens["attention_mask"].unsqueeze(-1).to(hidden.dtype)
                feats = (hidden * mask).sum(1) / mask.sum(1)
        self.register_buffer("table", feats.float())
        self.out_dim = dim
        self.proj = nn.Linear(feats.shape[-1], dim)

    def forward(self, task_index: torch.Tensor) -> torch.Tensor:
        _check_index(task_index, self.table.shape[0])
        return self.proj(self.table[task_index.long()])


def _check_index(task_index: torch.Tensor, num_tasks: int) -> None:
    if task_index.numel() and (task_index.min() < 0 or task_index.max() >= num_tasks):
        raise ValueError(
            f"key 'task_index': values must lie in [0, {num_tasks}), got range "
            f"[{task_index.min().item()}, {task_index.max().item()}]"
        )


def make_task_encoder(cfg: JOPATConfig) -> nn.Module | None:
    if cfg.task_conditioning == "none":
        return None
    if cfg.task_conditioning == "embedding":
        return TaskEmbedding(len(cfg.task_names))
    return TextTaskEncoder(cfg.text_encoder_path, cfg.task_names)


__all__ = ["TaskEmbedding", "TextTaskEncoder", "make_task_encoder", "task_index_of"]

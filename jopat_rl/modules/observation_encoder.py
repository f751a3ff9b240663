"""The conditioning encoder E_c: ResNet-18 over the two most recent RGB frames.

A torchvision ResNet-18 trunk (ImageNet normalisation, global average pool) is shared by
both frames (the tiny preset swaps in :func:`small_cnn` to train quickly on a CPU); their
512-d features, an optional proprioceptive state and an optional task embedding are
concatenated and projected to the conditioning vector ``c_t``.

Examples:
    >>> import torch
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import ObservationEncoder
    >>> cfg = JOPATConfig.tiny()
    >>> enc = ObservationEncoder(cfg)
    >>> frames = torch.randint(0, 256, (3, 2, 3, 64, 64), dtype=torch.uint8)
    >>> enc(frames).shape
    torch.Size([3, 128])
"""

from __future__ import annotations

import os

import torch
import torchvision
from torch import nn

from jopat_rl.config import JOPATConfig
from jopat_rl.modules.task_encoder import make_task_encoder
from jopat_rl.validation import check_finite, check_shape, check_uint8

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def load_resnet18(weights_path: str | os.PathLike | None = None) -> nn.Module:
    """torchvision ResNet-18 without its classifier; ImageNet weights from a local file.

    ``weights_path`` is a ``state_dict`` saved from ``torchvision.models.resnet18`` (for
    example the file torchvision itself downloads, ``resnet18-f37072fd.pth``). Nothing is
    downloaded: with no path the trunk is randomly initialised.
    """
    net = torchvision.models.resnet18(weights=None)
    if weights_path is not None:
        if not os.path.isfile(weights_path):
            raise FileNotFoundError(f"ResNet-18 weights file not found: {weights_path}")
        state = torch.load(weights_path, map_location="cpu", weights_only=True)
        missing, unexpected = net.load_state_dict(state, strict=False)
        # The classifier is dropped anyway; everything else must match.
        missing = [k for k in missing if not k.startswith("fc.")]
        if missing or [k for k in unexpected if not k.startswith("fc.")]:
            raise ValueError(
                f"{weights_path} is not a torchvision ResNet-18 state_dict: missing {missing[:5]}, "
                f"unexpected {unexpected[:5]}"
            )
    net.fc = nn.Identity()
    return net


def small_cnn(image_size: int, width: int = 32, out_dim: int = 512) -> nn.Module:
    """4 stride-2 conv layers with GroupNorm, then a linear map of the whole final feature map.

    The tiny preset's trunk. It flattens the ``image_size / 16`` square map instead of
    average-pooling it, so ``c_t`` keeps *where* things are; pooling made samples that differ
    only in object position nearly indistinguishable.
    """
    layers, c_in = [], 3
    for i in range(4):
        c_out = width * 2**i
        layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(8, c_out), nn.SiLU()]
        c_in = c_out
    side = -(-image_size // 16)
    layers += [nn.Flatten(), nn.Linear(c_in * side * side, out_dim)]
    return nn.Sequential(*layers)


class ObservationEncoder(nn.Module):
    """``(pixels_history [B, T, 3, H, W] uint8, state [B, S]?, task_index [B]?) -> c_t [B, D]``."""

    feature_dim = 512

    def __init__(self, cfg: JOPATConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = load_resnet18(cfg.encoder_weights) if cfg.encoder_backbone == "resnet18" else small_cnn(cfg.image_size)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        in_dim = cfg.obs_history * self.feature_dim
        self.state_proj = None
        if cfg.state_dim > 0:
            self.state_proj = nn.Sequential(nn.Linear(cfg.state_dim, 128), nn.SiLU(), nn.Linear(128, 128))
            in_dim += 128
        self.task_encoder = make_task_encoder(cfg)
        if self.task_encoder is not None:
            in_dim += self.task_encoder.out_dim
        self.proj = nn.Sequential(nn.Linear(in_dim, cfg.hidden_dim), nn.SiLU(), nn.Linear(cfg.hidden_dim, cfg.hidden_dim))

    def forward(
        self,
        pixels_history: torch.Tensor,
        state: torch.Tensor | None = None,
        task_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        cfg = self.cfg
        s = cfg.image_size
        check_shape("pixels_history", pixels_history, (cfg.obs_history, 3, s, s))
        check_uint8("pixels_history", pixels_history)
        b = pixels_history.shape[0]
        frames = pixels_history.flatten(0, 1).float() / 255.0
        frames = (frames - self.mean) / self.std
        feats = [self.backbone(frames).view(b, -1)]
        if self.state_proj is not None:
            if state is None:
                raise KeyError(f"key 'state' is missing: the config sets state_dim={cfg.state_dim}")
            check_shape("state", state, (cfg.state_dim,))
            check_finite("state", state)
            feats.append(self.state_proj(state.float()))
        if self.task_encoder is not None:
            if task_index is None:
                raise KeyError(f"key 'task_index' is missing: task_conditioning={cfg.task_conditioning!r}")
            feats.append(self.task_encoder(task_index.reshape(b)))
        return self.proj(torch.cat(feats, dim=-1))


__all__ = ["ObservationEncoder", "load_resnet18", "small_cnn"]

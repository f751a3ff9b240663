"""The conditioning encoder E_c: ResNet-18 over the two most recent RGB frames (of each camera).

A torchvision ResNet-18 trunk (ImageNet normalisation, global average pool) is shared by
both frames (the tiny preset swaps in :func:`small_cnn` to train quickly on a CPU); their
512-d features, an optional proprioceptive state and an optional task embedding are
concatenated and projected to the conditioning vector ``c_t``.

Several cameras (``JOPATConfig.num_views = V > 1``, not in the paper): ``pixels_history`` is
``[B, T, V, 3, H, W]``; the same trunk runs on every frame of every view, a learned view
embedding (zero at init) is added to each view's features, and the ``T * V`` feature vectors are
concatenated. The view embedding is JOPAT's own (no ecosystem module fuses camera features
this way); it tags each feature block with its camera so the block layout is not the only
thing telling views apart (e.g. when a checkpoint's views are reordered and finetuned). One view
(the default) has no view embedding: its parameters and outputs are the paper model's.

Examples:
    >>> import torch
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import ObservationEncoder
    >>> cfg = JOPATConfig.tiny()
    >>> enc = ObservationEncoder(cfg)
    >>> frames = torch.randint(0, 256, (3, 2, 3, 64, 64), dtype=torch.uint8)
    >>> enc(frames).shape
    torch.Size([3, 128])
    >>> two = ObservationEncoder(JOPATConfig.tiny(num_views=2))  # front + wrist camera
    >>> two(torch.randint(0, 256, (3, 2, 2, 3, 64, 64), dtype=torch.uint8)).shape
    torch.Size([3, 128])
"""

from __future__ import annotations

import os

import torch
import torchvision
from torch import nn

from jopat_rl.config import JOPATConfig
from jopat_rl.modules.task_encoder import make_task_encoder
from jopat_rl.validation import check_finite, check_index, check_shape, check_uint8

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


_RESNET18_LAYOUT = ("torchvision's ResNet-18 state_dict (resnet18-f37072fd.pth from "
                    "torchvision.models.ResNet18_Weights.IMAGENET1K_V1; python -m jopat_rl.pretrained_weights)")


def load_resnet18(weights_path: str | os.PathLike | None = None) -> nn.Module:
    """torchvision ResNet-18 without its classifier; ImageNet weights from a local file.

    ``weights_path`` is a ``state_dict`` saved from ``torchvision.models.resnet18`` (for
    example the file torchvision itself downloads, ``resnet18-f37072fd.pth``), read with
    ``weights_only=True`` so the file cannot run code. Every trunk tensor must be there with
    torchvision's shape (the classifier ``fc.*`` is dropped anyway); anything else is refused
    naming the file and what differs. Nothing is downloaded: with no path the trunk is randomly
    initialised (the stand-in of :meth:`~jopat_rl.config.JOPATConfig.paper_architecture`).
    """
    net = torchvision.models.resnet18(weights=None)
    if weights_path is not None:
        where = f"encoder_weights={str(weights_path)!r}"
        if not os.path.isfile(weights_path):
            raise FileNotFoundError(f"ResNet-18 weights file not found: {where} is not a file; expected {_RESNET18_LAYOUT}")
        try:
            state = torch.load(weights_path, map_location="cpu", weights_only=True)
        except Exception as err:  # not a torch file, truncated, or a pickle that is more than tensors
            raise ValueError(f"{where} could not be read as tensors ({type(err).__name__}: {str(err)[:200]}); "
                             f"expected {_RESNET18_LAYOUT}") from err
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise ValueError(f"{where} holds a {type(state).__name__}, not a state_dict of tensors; "
                             f"expected {_RESNET18_LAYOUT}")
        own = {k: v for k, v in net.state_dict().items() if not k.startswith("fc.")}
        missing = [k for k in own if k not in state]
        unexpected = [k for k in state if k not in own and not k.startswith("fc.")]
        shapes = [f"{k}: {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in own.items()
                  if k in state and state[k].shape != v.shape]
        if missing or unexpected or shapes:
            raise ValueError(f"{where} is not a torchvision ResNet-18 state_dict: {len(missing)} keys missing "
                             f"{missing[:4]}, {len(unexpected)} unexpected {unexpected[:4]}, {len(shapes)} shapes differ "
                             f"{shapes[:2]}; expected {_RESNET18_LAYOUT}")
        net.load_state_dict({k: state[k] for k in own}, strict=False)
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
    """``(pixels_history [B, T, 3, H, W] uint8, state [B, S]?, task_index [B]?) -> c_t [B, D]``.

    With ``cfg.num_views = V > 1``: ``pixels_history [B, T, V, 3, H, W]`` (view 0 = the tracked camera).
    """

    feature_dim = 512

    def __init__(self, cfg: JOPATConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = load_resnet18(cfg.encoder_weights) if cfg.encoder_backbone == "resnet18" else small_cnn(cfg.image_size)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        in_dim = cfg.obs_history * cfg.num_views * self.feature_dim
        self.view_embed = None
        if cfg.num_views > 1:  # zero init: a fresh multi-view model starts as plain concatenation
            self.view_embed = nn.Parameter(torch.zeros(cfg.num_views, self.feature_dim))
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
        check_shape("pixels_history", pixels_history, cfg.pixels_history_shape)
        check_uint8("pixels_history", pixels_history)
        b = pixels_history.shape[0]
        frames = pixels_history.reshape(-1, *pixels_history.shape[-3:]).float() / 255.0
        frames = (frames - self.mean) / self.std
        f = self.backbone(frames)
        if self.view_embed is not None:  # [B * T * V, 512] -> per view, plus its embedding
            f = f.view(b, cfg.obs_history, cfg.num_views, -1) + self.view_embed
        feats = [f.reshape(b, -1)]
        if self.state_proj is not None:
            if state is None:
                raise KeyError(f"key 'state' is missing: the config sets state_dim={cfg.state_dim}")
            check_shape("state", state, (cfg.state_dim,))
            check_finite("state", state)
            feats.append(self.state_proj(state.float()))
        if self.task_encoder is not None:
            if task_index is None:
                raise KeyError(f"key 'task_index' is missing: task_conditioning={cfg.task_conditioning!r}")
            check_index("task_index", task_index, b)
            feats.append(self.task_encoder(task_index.reshape(b)))
        return self.proj(torch.cat(feats, dim=-1))


__all__ = ["ObservationEncoder", "load_resnet18", "small_cnn"]

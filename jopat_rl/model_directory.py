"""The safe model directory: ``config.json`` + ``model.safetensors``, nothing pickled.

:meth:`JOPATWorldModel.save_pretrained(dir) <jopat_rl.modules.JOPATWorldModel.save_pretrained>` writes,
and :meth:`~jopat_rl.modules.JOPATWorldModel.from_pretrained` reads, the layout Hugging Face and LeRobot
use, for the same reason: loading a stranger's model must not run code.

===================== ======================================================================
file                  what it holds
===================== ======================================================================
``config.json``       ``format`` / ``format_version``; ``config``, the full
                      :class:`~jopat_rl.JOPATConfig` as plain JSON; ``weights``, the file name,
                      sha256 and byte size of ``model.safetensors``; ``frozen``, the identity and
                      checksum of each frozen encoder (below)
``model.safetensors`` the trainable weights and buffers, the action/state normaliser statistics
                      among them (they are buffers); ``safetensors`` reads tensors only
===================== ======================================================================

The frozen target encoder (state-dict prefix ``target_encoder.``, e.g. the SDXL VAE) is **not** copied:
it is referenced by its config fields (``latent_encoder``, ``latent_encoder_path``) and by
:func:`~jopat_rl.hashing.module_sha256` of the module as loaded. ``from_pretrained`` builds the encoder
from the (possibly overridden) path and refuses a different checksum: another VAE makes other latents,
and the model's latent head was trained on these. The ResNet-18 file ``encoder_weights`` only
initialises a trained encoder, whose trained weights *are* in ``model.safetensors``; its sha256 is
recorded for provenance, not checked.

The directory is published with :func:`jopat_rl.atomic.atomic_directory`; the sha256 of
``model.safetensors`` in ``config.json`` also catches a file truncated or changed later.

Example:
    >>> import tempfile
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.modules import JOPATWorldModel
    >>> d = tempfile.mkdtemp() + "/model"
    >>> JOPATWorldModel(JOPATConfig.tiny(depth=1)).save_pretrained(d)
    >>> sorted(p.name for p in __import__("pathlib").Path(d).iterdir())
    ['config.json', 'model.safetensors']
    >>> JOPATWorldModel.from_pretrained(d).cfg.depth
    1
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from torch import nn

from jopat_rl.hashing import module_sha256, sha256_file

__all__ = ["CONFIG_NAME", "WEIGHTS_NAME", "FORMAT", "FORMAT_VERSION", "frozen_record",
           "write_pretrained", "read_pretrained", "check_frozen", "FrozenEncoderMismatch"]

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT = "jopat-rl/world-model"
FORMAT_VERSION = 1


class FrozenEncoderMismatch(ValueError):
    """The frozen encoder that loads is not the one the model was saved with."""


def frozen_record(model: nn.Module) -> dict:
    """Identity and checksum of what ``model`` uses but a model directory does not copy."""
    cfg = model.cfg
    out = {}
    if cfg.has_latent:
        out["target_encoder"] = {"latent_encoder": cfg.latent_encoder, "latent_encoder_path": cfg.latent_encoder_path,
                                 "module_sha256": module_sha256(model.target_encoder)}
    if cfg.encoder_weights:
        p = cfg.encoder_weights
        # only the initialisation of a trained encoder, whose trained weights are saved: recorded, not checked
        out["encoder_weights"] = {"path": p, "sha256": sha256_file(p) if os.path.isfile(p) else None, "checked": False}
    if cfg.task_conditioning == "text":
        out["text_encoder"] = {"text_encoder_path": cfg.text_encoder_path, "checked": False}  # its table is saved
    return out


def write_pretrained(model: nn.Module, directory: str | os.PathLike, state: dict[str, torch.Tensor]) -> Path:
    """Publish ``directory`` atomically with ``model``'s config, ``state`` and the frozen-encoder record."""
    from safetensors.torch import save_file

    from jopat_rl.atomic import atomic_directory

    directory = Path(directory)
    # own contiguous CPU copies: safetensors refuses tensors that share storage or live on a GPU
    tensors = {k: v.detach().to("cpu", copy=True).contiguous() for k, v in state.items()}
    with atomic_directory(directory) as tmp:
        save_file(tensors, str(tmp / WEIGHTS_NAME), metadata={"format": "pt", "producer": FORMAT})
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": model.cfg.to_dict(),
                "weights": {"file": WEIGHTS_NAME, "sha256": sha256_file(tmp / WEIGHTS_NAME),
                            "bytes": (tmp / WEIGHTS_NAME).stat().st_size},
                "frozen": frozen_record(model)}
        (tmp / CONFIG_NAME).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return directory


def read_pretrained(directory: str | os.PathLike) -> dict:
    """``{"config", "state_dict", "frozen"}`` of a model directory; a missing, non-JSON, truncated or
    changed file is refused naming it. Nothing here can run code: JSON and safetensors only."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from jopat_rl.atomic import recover_directory

    directory = recover_directory(Path(directory))  # a save killed between its two renames left the old one aside
    if not directory.is_dir():
        raise FileNotFoundError(f"model directory {directory} does not exist")
    cfg_path, w_path = directory / CONFIG_NAME, directory / WEIGHTS_NAME
    lacking = [p.name for p in (cfg_path, w_path) if not p.is_file()]
    if lacking:
        raise FileNotFoundError(f"model directory {directory} lacks {lacking}: expected {CONFIG_NAME} and "
                                f"{WEIGHTS_NAME}, as JOPATWorldModel.save_pretrained writes")
    try:
        meta = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{cfg_path} is not JSON ({type(err).__name__}: {err}); nothing was loaded") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or not isinstance(meta.get("config"), dict):
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{cfg_path}: format is {got!r}, expected {FORMAT!r} with a 'config' mapping "
                         f"(a JOPATWorldModel.save_pretrained directory)")
    if int(meta.get("format_version", 0)) > FORMAT_VERSION:
        raise ValueError(f"{cfg_path}: format_version {meta['format_version']} is newer than this jopat-rl's "
                         f"{FORMAT_VERSION}; update jopat-rl")
    want = (meta.get("weights") or {}).get("sha256")
    if want is not None:
        got = sha256_file(w_path)
        if got != want:
            raise ValueError(f"{w_path} ({w_path.stat().st_size} bytes, sha256 {got[:12]}...) is not the file "
                             f"{CONFIG_NAME} records (sha256 {want[:12]}..., "
                             f"{(meta.get('weights') or {}).get('bytes')} bytes): truncated or changed; "
                             f"nothing was loaded")
    try:
        state = load_file(str(w_path))
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(f"{w_path} is not a readable safetensors file ({err}); nothing was loaded") from None
    return {"config": meta["config"], "state_dict": state, "frozen": meta.get("frozen") or {}}


def check_frozen(record: dict, model: nn.Module, where: str) -> None:
    """Refuse ``model`` if its frozen target encoder differs from the one ``record`` names."""
    rec = record.get("target_encoder")
    if not rec or not model.cfg.has_latent:
        return
    got = module_sha256(model.target_encoder)
    if got != rec.get("module_sha256"):
        cfg = model.cfg
        raise FrozenEncoderMismatch(
            f"{where}: the frozen target encoder that loaded (latent_encoder={cfg.latent_encoder!r}, "
            f"latent_encoder_path={cfg.latent_encoder_path!r}) has module sha256 {got[:12]}..., but the model was "
            f"saved with latent_encoder={rec.get('latent_encoder')!r}, latent_encoder_path="
            f"{rec.get('latent_encoder_path')!r}, sha256 {str(rec.get('module_sha256'))[:12]}... ({CONFIG_NAME}): "
            f"other weights make other latents than the ones this model learned; point latent_encoder_path at the "
            f"encoder it was saved with. Nothing was loaded")

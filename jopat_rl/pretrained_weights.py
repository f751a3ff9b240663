"""The paper's pretrained weights: where they live, the check every recipe runs first, and a fetcher.

:meth:`JOPATConfig.paper() <jopat_rl.config.JOPATConfig.paper>` is the paper's model, so it needs
two pretrained files that nothing in this package downloads by itself:

=================  ==========================================  ==========================================
weight             file layout                                 where it comes from
=================  ==========================================  ==========================================
SDXL VAE           a diffusers folder ``sdxl-vae/`` with        Hugging Face ``stabilityai/sdxl-vae``
(latent target)    ``config.json`` and
                   ``diffusion_pytorch_model.safetensors``
ResNet-18          torchvision's ``state_dict`` file            torchvision
(E_c, ImageNet)    ``resnet18-f37072fd.pth``                   ``ResNet18_Weights.IMAGENET1K_V1``
=================  ==========================================  ==========================================

Paths: the config fields ``latent_encoder_path`` and ``encoder_weights``. ``paper()`` fills the
ones not given with the default weights directory, ``$JOPAT_WEIGHTS`` or else
``~/.cache/jopat_rl/weights`` (:func:`weights_dir`), so that after ``python -m jopat_rl.pretrained_weights``
nothing needs to be passed.

:func:`check_weights` names *every* missing or malformed weight at once, with its layout and
source. ``paper()``, the recipes' up-front checks (``recipes/common/checks.py``) and
``JOPATWorldModel.__init__`` call it, so a missing file stops a run before any data or training
work; the files are read once per config (a config that passed is marked). It reads only
``config.json`` (cheap); the weights themselves are read, and their shapes checked, by the loaders
(:class:`~jopat_rl.modules.latent_encoder.SDXLVAELatentEncoder`,
:func:`~jopat_rl.modules.observation_encoder.load_resnet18`).

``python -m jopat_rl.pretrained_weights [--dir DIR] [--offline]``: with a network it fetches whatever is
missing (``huggingface_hub.snapshot_download`` and torchvision's own download) and writes the
sha256 of every file into ``DIR/manifest.json``; offline (``--offline``, ``HF_HUB_OFFLINE=1``, or a
failed download) it prints what is missing and where to put it, and exits 1. The fetch code path
is real but untested: the development machine has no network. The offline report and the
manifest are tested (tests/test_pretrained_weights.py).

Examples:
    >>> import tempfile
    >>> from jopat_rl import JOPATConfig
    >>> from jopat_rl.pretrained_weights import MissingWeightsError, check_weights
    >>> empty = tempfile.mkdtemp()
    >>> cfg = JOPATConfig.paper_architecture(latent_encoder="sdxl_vae", latent_encoder_path=empty)
    >>> try:
    ...     check_weights(cfg)
    ... except MissingWeightsError as err:
    ...     print(err.missing)
    ['sdxl_vae']
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from jopat_rl.hashing import sha256_file

if TYPE_CHECKING:
    from jopat_rl.config import JOPATConfig

WEIGHTS_ENV = "JOPAT_WEIGHTS"
DEFAULT_WEIGHTS_DIR = "~/.cache/jopat_rl/weights"
MANIFEST = "manifest.json"

SDXL_VAE_REPO = "stabilityai/sdxl-vae"
SDXL_VAE_DIRNAME = "sdxl-vae"
SDXL_VAE_FILES = ("config.json", "diffusion_pytorch_model.safetensors")
SDXL_SCALING_FACTOR = 0.13025

RESNET18_WEIGHTS = "ResNet18_Weights.IMAGENET1K_V1"
RESNET18_FILENAME = "resnet18-f37072fd.pth"
# torchvision names its files <arch>-<first 8 hex digits of the file's sha256>.pth
RESNET18_SHA256_PREFIX = "f37072fd"

__all__ = ["MissingWeightsError", "WeightSpec", "WEIGHTS", "weights_dir", "default_paths", "weight_problems",
           "check_weights", "sha256_file", "write_manifest", "status", "fetch", "main"]


class MissingWeightsError(FileNotFoundError):
    """Raised by :func:`check_weights`; ``missing`` lists the names (``sdxl_vae``, ``resnet18``) at fault."""

    def __init__(self, message: str, missing: list[str]):
        super().__init__(message)
        self.missing = missing

    def __str__(self) -> str:  # FileNotFoundError would print the args tuple
        return self.args[0]


@dataclass(frozen=True)
class WeightSpec:
    name: str  # key in the manifest and in MissingWeightsError.missing
    field: str  # the JOPATConfig field holding its path
    what: str
    layout: str
    source: str

    def default_path(self, root: str | os.PathLike | None = None) -> Path:
        root = weights_dir() if root is None else Path(root)
        return root / (SDXL_VAE_DIRNAME if self.name == "sdxl_vae" else RESNET18_FILENAME)

    def files(self, path: str | os.PathLike) -> list[Path]:
        """The files that make up this weight at ``path`` (checksummed in the manifest)."""
        path = Path(path)
        return [path / f for f in SDXL_VAE_FILES] if self.name == "sdxl_vae" else [path]


WEIGHTS = {
    "sdxl_vae": WeightSpec(
        "sdxl_vae", "latent_encoder_path", "the frozen SDXL VAE (latent target, latent_encoder='sdxl_vae')",
        f"a diffusers AutoencoderKL folder holding {' + '.join(SDXL_VAE_FILES)}",
        f"the Hugging Face repo {SDXL_VAE_REPO} (huggingface_hub.snapshot_download('{SDXL_VAE_REPO}', "
        f"allow_patterns={list(SDXL_VAE_FILES)}, local_dir=...))"),
    "resnet18": WeightSpec(
        "resnet18", "encoder_weights", "the ImageNet ResNet-18 of the conditioning encoder (encoder_weights)",
        f"torchvision's ResNet-18 state_dict file {RESNET18_FILENAME} (torch.save(resnet18().state_dict()))",
        f"torchvision's {RESNET18_WEIGHTS} (torchvision.models.{RESNET18_WEIGHTS}.get_state_dict(model_dir=...))"),
}


def weights_dir() -> Path:
    """``$JOPAT_WEIGHTS`` if set, else ``~/.cache/jopat_rl/weights``; read at each call (not at import)."""
    return Path(os.environ.get(WEIGHTS_ENV) or DEFAULT_WEIGHTS_DIR).expanduser()


def default_paths(root: str | os.PathLike | None = None) -> dict[str, str]:
    """``{config field: default path}`` of both weights under ``root`` (default :func:`weights_dir`)."""
    return {w.field: str(w.default_path(root)) for w in WEIGHTS.values()}


def _vae_config_problems(path: Path, cfg: JOPATConfig) -> list[str]:
    """What in the VAE folder's ``config.json`` disagrees with ``cfg``: read before any weight is."""
    try:
        vc = json.loads((path / "config.json").read_text())
    except (OSError, ValueError) as err:
        return [f"{path / 'config.json'} is not readable JSON ({err})"]
    out = []
    if vc.get("_class_name", "AutoencoderKL") != "AutoencoderKL":
        out.append(f"config.json _class_name is {vc.get('_class_name')!r}, expected 'AutoencoderKL'")
    sf = vc.get("scaling_factor")
    if not isinstance(sf, (int, float)) or not math.isclose(sf, SDXL_SCALING_FACTOR, rel_tol=1e-6):
        out.append(f"config.json scaling_factor is {sf!r}, expected the SDXL VAE's {SDXL_SCALING_FACTOR} "
                   f"(another VAE's latents have another scale)")
    if vc.get("latent_channels") != cfg.latent_channels:
        out.append(f"config.json latent_channels is {vc.get('latent_channels')!r}, the model config's "
                   f"latent_channels is {cfg.latent_channels}")
    blocks = vc.get("block_out_channels") or vc.get("down_block_types") or ()
    # diffusers' Encoder halves the resolution in every down block but the last
    down = 2 ** (len(blocks) - 1) if blocks else None
    if down != cfg.latent_downsample:
        out.append(f"config.json has {len(blocks)} down blocks, a downsampling of {down}; the model config's "
                   f"latent_downsample is {cfg.latent_downsample} ({cfg.image_size}px -> {cfg.latent_size})")
    return out


def weight_problems(cfg: JOPATConfig) -> dict[str, str]:
    """``{weight name: what is wrong}`` for every pretrained weight ``cfg`` needs; empty when all are there."""
    out = {}
    if cfg.latent_encoder == "sdxl_vae" and cfg.has_latent:
        p = cfg.latent_encoder_path
        if not p:
            out["sdxl_vae"] = "latent_encoder_path is not set"
        elif not os.path.isdir(p):
            out["sdxl_vae"] = f"latent_encoder_path={p!r} is not a folder"
        else:
            lacking = [f for f in SDXL_VAE_FILES if not os.path.isfile(os.path.join(p, f))]
            if lacking:
                out["sdxl_vae"] = f"latent_encoder_path={p!r} lacks {lacking}"
            else:
                bad = _vae_config_problems(Path(p), cfg)
                if bad:
                    out["sdxl_vae"] = f"latent_encoder_path={p!r}: " + "; ".join(bad)
    if cfg.encoder_backbone == "resnet18" and cfg.encoder_weights and not os.path.isfile(cfg.encoder_weights):
        out["resnet18"] = f"encoder_weights={cfg.encoder_weights!r} is not a file"
    return out


def _report(problems: dict[str, str], root: Path | None = None) -> str:
    lines = []
    for name, why in problems.items():
        w = WEIGHTS[name]
        lines += [f"  - {name}: {w.what}: {why}",
                  f"      expected: {w.layout}",
                  f"      from:     {w.source}",
                  f"      default:  {w.default_path(root)} (config field {w.field})"]
    return "\n".join(lines)


_CHECKED = "_pretrained_weights_checked"  # set on a config whose weights passed, with the fields checked


def _weight_fields(cfg: JOPATConfig) -> tuple:
    return (cfg.latent_encoder, cfg.latent_encoder_path, cfg.encoder_backbone, cfg.encoder_weights, cfg.variant,
            cfg.latent_channels, cfg.latent_downsample, cfg.image_size)


def check_weights(cfg: JOPATConfig) -> None:
    """Raise :class:`MissingWeightsError` naming every pretrained weight ``cfg`` needs that is missing
    or malformed, with its expected layout and source. Call it before any data or training work.

    A config whose weights passed is marked (for the fields read here), so the callers along one
    build (:meth:`JOPATConfig.paper`, the recipes' up-front checks, the model that loads the weights)
    read the files once."""
    fields = _weight_fields(cfg)
    if cfg.__dict__.get(_CHECKED) == fields:
        return
    problems = weight_problems(cfg)
    if problems:
        raise MissingWeightsError(
            f"the model needs pretrained weights that are not there ({', '.join(problems)}):\n{_report(problems)}\n"
            f"Fetch them on a machine with a network with `python -m jopat_rl.pretrained_weights` (into "
            f"${WEIGHTS_ENV} or {DEFAULT_WEIGHTS_DIR}), copy them to the paths above, or use "
            f"JOPATConfig.paper_architecture() (weight-free stand-ins: pooled-pixel latents, random ResNet-18).",
            list(problems))
    cfg.__dict__[_CHECKED] = fields


def _present(root: Path) -> dict[str, bool]:
    return {n: all(f.is_file() for f in w.files(w.default_path(root))) for n, w in WEIGHTS.items()}


def write_manifest(root: str | os.PathLike | None = None) -> dict:
    """Write ``root/manifest.json`` (atomically): the sha256 and size of every file of every weight present
    under ``root``, with its source. Returns the manifest."""
    from jopat_rl.atomic import atomic_write_text

    root = weights_dir() if root is None else Path(root)
    manifest = {}
    for name, present in _present(root).items():
        if not present:
            continue
        w = WEIGHTS[name]
        base = w.default_path(root)
        manifest[name] = {"source": w.source, "path": str(base.relative_to(root)),
                          "files": {str(f.relative_to(root)): {"sha256": sha256_file(f), "bytes": f.stat().st_size}
                                    for f in w.files(base)}}
    atomic_write_text(root / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


def status(root: str | os.PathLike | None = None) -> dict[str, str]:
    """``{weight name: "ok" | "missing: ..." | "checksum mismatch: ..."}`` for the files under ``root``
    (checked against ``root/manifest.json`` when it lists them)."""
    root = weights_dir() if root is None else Path(root)
    try:
        manifest = json.loads((root / MANIFEST).read_text())
    except (OSError, ValueError):
        manifest = {}
    out = {}
    for name, w in WEIGHTS.items():
        base = w.default_path(root)
        lacking = [str(f) for f in w.files(base) if not f.is_file()]
        if lacking:
            out[name] = f"missing: {', '.join(lacking)}"
            continue
        recorded = (manifest.get(name) or {}).get("files", {})
        bad = [rel for rel, r in recorded.items() if sha256_file(root / rel) != r.get("sha256")]
        out[name] = f"checksum mismatch: {bad} differ from {root / MANIFEST}" if bad else "ok"
    return out


def fetch(root: str | os.PathLike | None = None, names: tuple[str, ...] = tuple(WEIGHTS)) -> None:
    """Download ``names`` into ``root``. Needs a network; untested here (the development machine has none)."""
    root = weights_dir() if root is None else Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if "sdxl_vae" in names:
        from huggingface_hub import snapshot_download

        # Only the diffusers files: the repo also holds sdxl_vae.safetensors, a second 335 MB copy
        # of the same weights in the single-file layout.
        snapshot_download(SDXL_VAE_REPO, allow_patterns=list(SDXL_VAE_FILES),
                          local_dir=str(WEIGHTS["sdxl_vae"].default_path(root)))
    if "resnet18" in names:
        from torchvision.models import ResNet18_Weights

        # torchvision writes <model_dir>/resnet18-f37072fd.pth and checks it against the name's hash prefix
        ResNet18_Weights.IMAGENET1K_V1.get_state_dict(progress=True, model_dir=str(root), check_hash=True,
                                                      weights_only=True)


def _offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jopat_rl.pretrained_weights", description=__doc__.split("\n\n")[0])
    p.add_argument("--dir", default=None, help=f"weights directory (default ${WEIGHTS_ENV} or {DEFAULT_WEIGHTS_DIR})")
    p.add_argument("--offline", action="store_true", help="download nothing: report what is missing")
    args = p.parse_args(argv)
    root = Path(args.dir).expanduser() if args.dir else weights_dir()
    missing = tuple(n for n, ok in _present(root).items() if not ok)
    if missing and not (args.offline or _offline()):
        try:
            fetch(root, missing)
        except Exception as err:  # no network, no huggingface_hub, a refused URL: report below
            print(f"fetching {list(missing)} failed: {type(err).__name__}: {err}", file=sys.stderr)
    missing = tuple(n for n, ok in _present(root).items() if not ok)
    if missing:
        problems = {n: f"not found under {root}" for n in missing}
        print(f"missing pretrained weights in {root}:\n{_report(problems, root)}\n"
              f"Put them at the default paths above (or set ${WEIGHTS_ENV} to a folder holding them), "
              f"then run `python -m jopat_rl.pretrained_weights --dir {root}` again to record their checksums.", file=sys.stderr)
        return 1
    st = status(root)  # against the manifest written before: a changed file is reported, not re-recorded
    for name, s in st.items():
        print(f"{name}: {s} ({WEIGHTS[name].default_path(root)})")
    if any(s != "ok" for s in st.values()):
        return 1
    manifest = write_manifest(root)
    res = manifest["resnet18"]["files"][RESNET18_FILENAME]["sha256"]
    if not res.startswith(RESNET18_SHA256_PREFIX):
        print(f"note: {RESNET18_FILENAME} has sha256 {res[:8]}..., torchvision's file starts with "
              f"{RESNET18_SHA256_PREFIX}: not the ImageNet weights torchvision publishes", file=sys.stderr)
    print(f"checksums in {root / MANIFEST}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

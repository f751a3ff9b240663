"""The run directory every recipe writes into."""

from __future__ import annotations

from pathlib import Path


def make_run_dir(cfg) -> Path:
    """``cfg.run_dir``, created (with its parents) if it does not exist yet."""
    p = Path(cfg.run_dir)
    p.mkdir(parents=True, exist_ok=True)
    return p

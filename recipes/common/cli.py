"""Command-line glue: ``--smoke`` -> the recipe's ``smoke.yaml``, and a clean one-screen error
(exit status 2) for a wrong config value or data path.

Recipes run as modules from the repository root (``python -m recipes.quickstart.main``), so they
import this checkout's ``jopat_rl`` and ``recipes`` without touching ``sys.path``."""

from __future__ import annotations

import os
import sys


def bootstrap() -> None:
    """Process-wide settings of a recipe run: headless MuJoCo rendering unless the user chose a backend."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def translate_argv(argv: list[str] | None = None) -> None:
    """``--smoke`` selects ``smoke.yaml`` (the small config a test runs in about a minute)."""
    argv = sys.argv if argv is None else argv
    if "--smoke" in argv:
        argv.remove("--smoke")
        argv.append("--config-name=smoke")


def run_or_exit(fn, cfg):
    """Call ``fn(cfg)``; print config errors as a short message (no traceback) and exit 2."""
    from recipes.common.recipe_config import RecipeConfigError

    try:
        return fn(cfg)
    except RecipeConfigError as err:
        print(f"\n{err}\n", file=sys.stderr)
        sys.exit(2)

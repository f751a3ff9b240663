"""Command-line glue shared by every recipe: ``--smoke`` -> the recipe's ``smoke.yaml``, Hydra, and a
clean one-screen error (exit status 2) for a wrong config value or data path.

Recipes run as modules from the repository root (``python -m recipes.quickstart.main``), so they
import this checkout's ``jopat_rl`` and ``recipes`` without touching ``sys.path``. Each recipe's
``main.py`` defines ``run(cfg)`` and ends with ``cli.main(run, __file__)``.
"""

from __future__ import annotations

import sys
from pathlib import Path


def translate_argv(argv: list[str] | None = None) -> None:
    """``--smoke`` selects ``smoke.yaml`` (the small config the tests run)."""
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


def main(run, recipe_file: str, config_name: str = "config") -> None:
    """Run ``run(cfg)`` on the Hydra config of the recipe whose ``main.py`` is ``recipe_file``."""
    import hydra

    translate_argv()
    config_dir = Path(recipe_file).resolve().parent
    if not any(a.startswith("hydra.job.name=") for a in sys.argv):
        # the log is <recipe>.log, as with a script per recipe. The override goes next to the user's overrides:
        # Hydra's argparse takes one run of positional overrides, so one inserted before an option
        # (`--config-name=paper_libero data.root=...`) would make the user's overrides unrecognized arguments
        at = next((i for i, a in enumerate(sys.argv[1:], 1) if "=" in a and not a.startswith("-")), len(sys.argv))
        sys.argv.insert(at, f"hydra.job.name={config_dir.name}")
    config_dir = str(config_dir)

    @hydra.main(config_path=config_dir, config_name=config_name, version_base=None)
    def _main(cfg) -> None:
        run_or_exit(run, cfg)

    _main()

"""Puts ``recipes/conf`` on Hydra's config search path, so that every recipe's config composes the shared
groups (``pretrain: tiny``, ``finetune: paper``, ``model: tiny``, ``eval: metaworld``, ``common``) through its
``defaults`` list instead of copying them.

A search-path plugin rather than ``hydra.searchpath`` in the YAML: Hydra reads ``hydra.searchpath`` only from
the primary config, and a recipe's ``smoke.yaml`` or ``paper_*.yaml`` is the primary config that includes its
``config.yaml``. Hydra imports every module of the ``hydra_plugins`` namespace package on ``sys.path``; the
recipes run from the repository root (``python -m recipes.<name>.main``, pytest's ``pythonpath = ["."]``), so
this one is found.
"""

from pathlib import Path

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

CONF_DIR = Path(__file__).resolve().parents[2] / "recipes" / "conf"


class JopatRecipesSearchPath(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider="jopat-recipes", path=f"file://{CONF_DIR}")
